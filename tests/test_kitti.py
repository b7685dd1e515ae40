"""KITTI-style .bin reading and writing, column inference, and the real nuScenes scan."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from _shared import REAL_SCAN, SHARED, random_points  # noqa: F401

from mural.data.kitti import (
    AmbiguousColumnsWarning,
    BinFileError,
    BinFolderSource,
    infer_columns,
    load_bin_frame,
    load_pcd_bin,
    read_bin,
    write_bin,
)


@pytest.mark.parametrize("cols", [4, 5])
def test_write_read_round_trip(tmp_path, cols):
    pts = random_points(37, cols)
    path = write_bin(tmp_path / "sub" / "a.bin", pts)
    np.testing.assert_array_equal(read_bin(path, cols), pts)
    assert [p.name for p in path.parent.iterdir()] == ["a.bin"]  # no temp file left behind


def test_write_converts_to_float32_and_rejects_bad_shapes(tmp_path):
    pts = random_points(8, 4).astype(np.float64)
    back = read_bin(write_bin(tmp_path / "a.bin", pts), 4)
    np.testing.assert_array_equal(back, pts.astype(np.float32))
    with pytest.raises(BinFileError, match=r"b\.bin.*\(N, 4\) or \(N, 5\).*\(8, 3\)"):
        write_bin(tmp_path / "b.bin", np.zeros((8, 3), np.float32))
    assert not (tmp_path / "b.bin").exists()


def test_inference_rule(tmp_path):
    # 16-byte rows only -> 4 columns; 20-byte rows only -> 5; both -> 4 (KITTI default), warned.
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # only the ambiguous size may warn
        assert infer_columns(write_bin(tmp_path / "a.bin", random_points(3, 4))) == 4  # 48 bytes
        assert infer_columns(write_bin(tmp_path / "b.bin", random_points(3, 5))) == 5  # 60 bytes
        assert infer_columns(write_bin(tmp_path / "d.pcd.bin", random_points(4, 5))) == 5
        assert infer_columns(write_bin(tmp_path / "e.bin", random_points(0, 4))) == 4  # empty
    with pytest.warns(AmbiguousColumnsWarning, match=r"c\.bin: its size \(80 bytes\) fits both "
                      r"4 and 5 .*read as 4.*--columns 5"):
        assert infer_columns(write_bin(tmp_path / "c.bin", random_points(4, 5))) == 4


def test_truncated_file_names_file_and_size(tmp_path):
    path = write_bin(tmp_path / "t.bin", random_points(10, 4))
    path.write_bytes(path.read_bytes()[:-3])
    with pytest.raises(BinFileError, match=r"t\.bin: 157 bytes .*truncated"):
        read_bin(path)
    path.write_bytes(path.read_bytes()[:-1])  # 156 bytes = 39 floats: neither 4 nor 5 columns
    with pytest.raises(BinFileError, match=r"t\.bin: 156 bytes fits neither 4 nor 5"):
        read_bin(path)


def test_wrong_column_count(tmp_path):
    path = write_bin(tmp_path / "w.bin", random_points(3, 4))  # 48 bytes
    with pytest.raises(BinFileError, match=r"w\.bin: 48 bytes .*5-column.*wrong column count"):
        read_bin(path, 5)
    with pytest.raises(BinFileError, match="columns must be 4 or 5, got 3"):
        read_bin(path, 3)
    with pytest.raises(FileNotFoundError, match="missing.bin"):
        read_bin(tmp_path / "missing.bin")


def test_nan_rows_are_dropped_with_a_counted_warning(tmp_path):
    pts = random_points(10, 4)
    pts[[2, 7], 1] = np.nan
    path = write_bin(tmp_path / "n.bin", pts)
    with pytest.warns(UserWarning, match=r"n\.bin: dropped 2 of 10 points"):
        frame = load_bin_frame(path, 4)
    assert frame.cloud.num_points == 8 and np.isfinite(frame.cloud.points).all()


def test_plain_five_column_bin_keeps_time_lag(tmp_path):
    pts = random_points(6, 5)
    frame = load_bin_frame(write_bin(tmp_path / "x.bin", pts), 5)
    np.testing.assert_array_equal(frame.cloud.points, pts)
    assert not frame.has_annotations and np.array_equal(frame.ego_pose, np.eye(4))


def test_folder_infers_one_column_count_for_all_files(tmp_path):
    # 3 and 4 rows of 5 columns: 60 bytes (5 only) and 80 bytes (ambiguous alone).
    write_bin(tmp_path / "000000.bin", random_points(3, 5, 1))
    write_bin(tmp_path / "000001.bin", random_points(4, 5, 2))
    (tmp_path / "notes.txt").write_text("ignored")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the 60-byte file settles it: nothing to warn about
        src = BinFolderSource(tmp_path)
    frames = list(src)
    assert len(src) == 2 and [f.cloud.num_points for f in frames] == [3, 4]
    assert [f.index_in_scene for f in frames] == [0, 1]
    assert frames[1].timestamp == pytest.approx(0.1) and frames[0].scene == tmp_path.name


def test_folder_that_fits_both_layouts_warns_once_and_columns_settles_it(tmp_path):
    pts = random_points(4, 5, 3)  # 80 bytes: 4 or 5 columns
    write_bin(tmp_path / "a.bin", pts)
    with pytest.warns(AmbiguousColumnsWarning, match="every .bin file fits both") as caught:
        src = BinFolderSource(tmp_path)
    assert len(caught) == 1 and src[0].cloud.num_points == 5
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(BinFolderSource(tmp_path, 5)[0].cloud.points, pts)


def test_folder_with_conflicting_layouts_is_an_error(tmp_path):
    write_bin(tmp_path / "a.bin", random_points(3, 5))  # 60 bytes: 5 only
    write_bin(tmp_path / "b.bin", random_points(3, 4))  # 48 bytes: 4 only
    with pytest.raises(BinFileError, match="do not share one column count"):
        BinFolderSource(tmp_path)


@pytest.mark.skipif(not REAL_SCAN.exists(), reason=f"real scan not present ({REAL_SCAN}); "
                    "../shared is not beside this checkout")
def test_real_nuscenes_scan_loads_as_single_sweep():
    raw = np.fromfile(REAL_SCAN, np.float32).reshape(-1, 5)
    frame = load_pcd_bin(REAL_SCAN)
    assert frame.cloud.num_points == 34_688 == len(raw)
    np.testing.assert_array_equal(frame.cloud.points[:, :4], raw[:, :4])
    assert np.all(frame.cloud.points[:, 4] == 0)  # ring replaced by time_lag 0
    assert frame.timestamp == pytest.approx(1532402927.647951)
    # Size is divisible by both 16 and 20 bytes: the .pcd.bin suffix is what makes it 5 columns.
    assert REAL_SCAN.stat().st_size % 80 == 0 and infer_columns(REAL_SCAN) == 5
