"""open_source recognises each kind of source; summarize counts what is there."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from _nuscenes_scene import make_scene
from _shared import REAL_SCAN, random_points

from mural.data.kitti import BinFileSource, BinFolderSource, write_bin
from mural.data.nuscenes import NuScenesLayoutError, NuScenesSource
from mural.data.nuscenes_export import export_nuscenes
from mural.data.sources import FrameSource, SourceError, open_source, summarize


@pytest.fixture(scope="module")
def scenes():
    return [make_scene("s1", 0, keyframes=2), make_scene("s2", 1, keyframes=3)]


@pytest.fixture(scope="module")
def export(tmp_path_factory, scenes):
    root = tmp_path_factory.mktemp("nus")
    export_nuscenes(scenes, root)
    return root


def test_nuscenes_folder(export):
    src = open_source(export, sweeps=3)
    assert isinstance(src, NuScenesSource) and isinstance(src, FrameSource)
    assert src.version == "v1.0-synth" and len(src) == 5
    assert src[4].scene == "s2" and src[4].cloud.points[:, 4].max() == pytest.approx(0.1)
    # default_splits: the last ceil(2 / 5) = 1 scene is val.
    assert {f.scene for f in open_source(export, split="val")} == {"s2"}
    assert len(open_source(export / "v1.0-synth")) == 5  # the table folder means its parent


def test_two_versions_need_a_name(export, tmp_path, scenes):
    root = tmp_path / "two"
    shutil.copytree(export, root)
    export_nuscenes(scenes[:1], root, version="v1.0-other")
    with pytest.raises(NuScenesLayoutError, match="found 2 .*v1.0-other, v1.0-synth"):
        open_source(root)
    assert len(open_source(root, version="v1.0-other")) == 2


def test_bin_folder_and_file(tmp_path):
    for i in range(3):
        write_bin(tmp_path / f"{i:06d}.bin", random_points(5 + i, 4, i))
    src = open_source(tmp_path)
    assert isinstance(src, BinFolderSource) and len(src) == 3
    one = open_source(tmp_path / "000002.bin")
    assert isinstance(one, BinFileSource) and [f.cloud.num_points for f in one] == [7]
    with pytest.raises(SourceError, match="have no splits"):
        open_source(tmp_path, split="val")


def test_columns_reach_bin_sources_and_are_refused_for_nuscenes(tmp_path, export):
    pts = random_points(4, 5, 7)  # 80 bytes: read as 4 columns unless told
    write_bin(tmp_path / "scan.bin", pts)
    for path in (tmp_path / "scan.bin", tmp_path):
        (frame,) = open_source(path, columns=5)
        np.testing.assert_array_equal(frame.cloud.points, pts)
    with pytest.raises(SourceError, match="columns must be 4 or 5.*got 3"):
        open_source(tmp_path, columns=3)
    with pytest.raises(SourceError, match="nuScenes folder's point files always have 5 columns"):
        open_source(export, columns=5)


def test_unknown_sources_are_clear_errors(tmp_path):
    (tmp_path / "readme.txt").write_text("x")
    with pytest.raises(SourceError, match="not a known data source"):
        open_source(tmp_path)
    with pytest.raises(SourceError, match="not a point file"):
        open_source(tmp_path / "readme.txt")
    with pytest.raises(SourceError, match="no such file or folder"):
        open_source(tmp_path / "nothing")


def test_summarize_counts_frames_points_and_boxes(export, scenes):
    frames = [f for s in scenes for f in s.keyframes]
    summary = summarize(open_source(export))
    points = np.array([f.cloud.num_points for f in frames])
    assert (summary.frames, summary.scenes, summary.annotated_frames) == (5, 2, 5)
    assert summary.points_min == points.min() and summary.points_max == points.max()
    assert summary.points_mean == pytest.approx(points.mean())
    expected: dict[str, int] = {}
    for f in frames:
        for n in f.boxes.names:
            expected[n] = expected.get(n, 0) + 1
    assert summary.boxes_per_class == expected and summary.boxes == sum(expected.values())
    table = summary.format_table()
    rows = dict(line.strip().rsplit(None, 1) for line in table.splitlines())
    assert rows["frames"] == "5" and rows["points per frame (max)"] == str(points.max())
    assert all(rows[name] == str(n) for name, n in expected.items())


def test_summarize_empty():
    s = summarize([])
    assert (s.frames, s.points_mean, s.boxes) == (0, 0.0, 0)


@pytest.mark.skipif(not REAL_SCAN.exists(), reason=f"real scan not present ({REAL_SCAN})")
def test_real_scan_as_source():
    summary = summarize(open_source(REAL_SCAN))
    assert (summary.frames, summary.points_min, summary.boxes) == (1, 34_688, 0)
