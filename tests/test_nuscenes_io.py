"""nuScenes export -> devkit -> loader round trips, on a small hand-built scene.

The scene: an ego that drives and turns, sweeps at 20 Hz, a keyframe every 10 sweeps (the
first one with only 3 earlier sweeps), three objects moving at constant world velocity (one of
them appears late), points sampled on the objects and on the background.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
from pathlib import Path

import numpy as np
import pytest
from _nuscenes_scene import OBJECTS, make_scene

from mural.data.nuscenes import NuScenesLayoutError, NuScenesSource, open_devkit
from mural.data.nuscenes_export import ExportError, export_nuscenes
from mural.data.records import SweepSequence


@pytest.fixture(scope="module")
def scenes() -> list[SweepSequence]:
    return [make_scene("synth-0001", 0), make_scene("synth-0002", 1, keyframes=3)]


@pytest.fixture(scope="module")
def export(tmp_path_factory, scenes):
    root = tmp_path_factory.mktemp("nus")
    export_nuscenes(scenes, root, version="v1.0-synth", splits={"train": ["synth-0001"],
                                                                  "val": ["synth-0002"]})
    return root


@pytest.fixture(scope="module")
def nusc(export):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version="v1.0-synth", dataroot=str(export), verbose=False)


def angle_diff(a, b):
    return (np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi


def test_devkit_loads_export_and_reads_every_sweep(nusc, scenes, export):
    assert len(nusc.scene) == 2 and len(nusc.sample) == 7
    assert len(nusc.sample_data) == sum(len(s.sweeps) for s in scenes)
    for seq in scenes:
        scene = next(s for s in nusc.scene if s["name"] == seq.name)
        sample = nusc.get("sample", scene["first_sample_token"])
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        while sd["prev"]:  # walk to the first sweep, then compare every sweep in order
            sd = nusc.get("sample_data", sd["prev"])
        for i, sweep in enumerate(seq.sweeps):
            raw = np.fromfile(export / sd["filename"], np.float32).reshape(-1, 5)
            np.testing.assert_array_equal(raw, sweep.points)
            assert sd["is_key_frame"] == (i in seq.keyframe_indices)
            assert sd["filename"].startswith("samples/" if sd["is_key_frame"] else "sweeps/")
            assert sd["timestamp"] == round(sweep.timestamp * 1e6)
            sd = nusc.get("sample_data", sd["next"]) if sd["next"] else None
        assert sd is None


def test_instances_are_linked_and_velocity_matches_motion(nusc):
    from nuscenes.eval.detection.utils import category_to_detection_name

    for inst in nusc.instance:
        chain, tok = [], inst["first_annotation_token"]
        while tok:
            chain.append(tok)
            tok = nusc.get("sample_annotation", tok)["next"]
        assert len(chain) == inst["nbr_annotations"] and chain[-1] == inst["last_annotation_token"]
    for ann in nusc.sample_annotation:
        name = category_to_detection_name(ann["category_name"])
        obj = next(o for o in OBJECTS if o[0] == name)
        # Constant velocity: the devkit's finite differences recover it up to microsecond
        # timestamp rounding (1 us over 0.5 s is 2e-6 relative).
        np.testing.assert_allclose(nusc.box_velocity(ann["token"])[:2], obj[3], atol=1e-4)


def test_num_lidar_pts_counts_merged_points_in_box(nusc):
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box

    checked = 0
    for sample in nusc.sample:
        pc, _ = LidarPointCloud.from_file_multisweep(
            nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=10, min_distance=0.0
        )
        _, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
        for box in boxes:
            ann = nusc.get("sample_annotation", box.token)
            assert int(points_in_box(box, pc.points[:3]).sum()) == ann["num_lidar_pts"]
            checked += ann["num_lidar_pts"] > 0
    assert checked > 10


def test_loader_returns_the_original_frames(export, scenes):
    src = NuScenesSource(export, sweeps=10)
    originals = [f for s in scenes for f in s.keyframes]
    assert len(src) == len(originals)
    for orig, got in zip(originals, src, strict=True):
        assert (got.token, got.scene, got.index_in_scene) == (orig.token, orig.scene,
                                                               orig.index_in_scene)
        assert got.timestamp == pytest.approx(orig.timestamp, abs=1e-6)
        np.testing.assert_allclose(got.ego_pose, orig.ego_pose, atol=1e-9)
        np.testing.assert_allclose(got.cloud.points[:, :4], orig.cloud.points[:, :4], atol=2e-5)
        np.testing.assert_allclose(got.cloud.points[:, 4], orig.cloud.points[:, 4], atol=2e-6)
        a, b = got.boxes.data, orig.boxes.data
        assert got.boxes.names == orig.boxes.names and got.attributes == orig.attributes
        np.testing.assert_allclose(a[:, :6], b[:, :6], atol=1e-4)
        np.testing.assert_allclose(angle_diff(a[:, 6], b[:, 6]), 0, atol=1e-5)
        np.testing.assert_allclose(a[:, 7:], b[:, 7:], atol=1e-3)  # devkit velocity, see above
        np.testing.assert_array_equal(got.num_lidar_pts, orig.num_lidar_pts)
        expected_vis = np.select([orig.visibility < t for t in (0.4, 0.6, 0.8)], [0.2, 0.5, 0.7],
                                 0.9)
        np.testing.assert_allclose(got.visibility, expected_vis)
    # One instance token per original object id per scene, the same across keyframes.
    tokens = {}
    for orig, got in zip(originals, src, strict=True):
        for oid, tok in zip(orig.instance_ids, got.instance_ids, strict=True):
            assert tokens.setdefault((orig.scene, oid), tok) == tok
    assert len(set(tokens.values())) == len(tokens)


def test_loader_merge_agrees_with_devkit_multisweep(export, nusc):
    from nuscenes.utils.data_classes import LidarPointCloud

    src = NuScenesSource(export, scenes=["synth-0001"], sweeps=5)
    for frame in src:
        pc, times = LidarPointCloud.from_file_multisweep(
            nusc, nusc.get("sample", frame.token), "LIDAR_TOP", "LIDAR_TOP", nsweeps=5,
            min_distance=0.0,
        )
        # The devkit concatenates newest first; we concatenate oldest first.
        ours = by_sweep(frame.cloud.points)
        np.testing.assert_allclose(ours[:, :4], pc.points.T, atol=2e-5)
        np.testing.assert_allclose(ours[:, 4], times[0], atol=1e-6)


def test_non_identity_calibration_matches_devkit(export, tmp_path):
    """Real nuScenes has a rotated, offset LIDAR_TOP; the loader must agree with the devkit."""
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.data_classes import LidarPointCloud
    from pyquaternion import Quaternion

    copy = tmp_path / "calib"
    shutil.copytree(export, copy)
    table = copy / "v1.0-synth" / "calibrated_sensor.json"
    calib = json.loads(table.read_text())
    calib[0]["translation"] = [0.94, 0.01, 1.84]  # about nuScenes' LIDAR_TOP mount
    calib[0]["rotation"] = [0.7071, 0.0015, 0.0, -0.7071]
    table.write_text(json.dumps(calib))
    nusc = NuScenes(version="v1.0-synth", dataroot=str(copy), verbose=False)
    for frame in NuScenesSource(copy, scenes=["synth-0001"], sweeps=10):
        sample = nusc.get("sample", frame.token)
        pc, times = LidarPointCloud.from_file_multisweep(
            nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=10, min_distance=0.0
        )
        ours = by_sweep(frame.cloud.points)
        np.testing.assert_allclose(ours[:, :4], pc.points.T, atol=5e-5)
        np.testing.assert_allclose(ours[:, 4], times[0], atol=1e-6)
        _, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
        expected = np.array([[*b.center, b.wlh[1], b.wlh[0], b.wlh[2]] for b in boxes])
        np.testing.assert_allclose(frame.boxes.data[:, :6], expected, atol=1e-4)
        yaws = [b.orientation.yaw_pitch_roll[0] for b in boxes]
        np.testing.assert_allclose(angle_diff(frame.boxes.data[:, 6], yaws), 0, atol=1e-5)
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pose = Quaternion(nusc.get("ego_pose", sd["ego_pose_token"])["rotation"])
        lidar_from_world = (pose * Quaternion(calib[0]["rotation"])).rotation_matrix.T
        vel = [(lidar_from_world @ nusc.box_velocity(b.token))[:2] for b in boxes]
        np.testing.assert_allclose(frame.boxes.data[:, 7:], vel, atol=1e-4)


def test_one_sweep_is_the_keyframe_alone(export, scenes):
    src = NuScenesSource(export, scenes=["synth-0002"], sweeps=1)
    seq = scenes[1]
    for frame, k in zip(src, seq.keyframe_indices, strict=True):
        assert frame.cloud.num_points == len(seq.sweeps[k].points)
        assert np.all(frame.cloud.points[:, 4] == 0)


def test_splits_file_selects_scenes(export):
    assert {f.scene for f in NuScenesSource(export, scenes="val")} == {"synth-0002"}
    assert {f.scene for f in NuScenesSource(export, scenes="train")} == {"synth-0001"}
    splits = json.loads((export / "v1.0-synth" / "splits.json").read_text())
    assert splits["synth_val"] == ["synth-0002"]  # the alias the devkit's DetectionEval takes
    with pytest.raises(NuScenesLayoutError, match="unknown split 'nope'"):
        NuScenesSource(export, scenes="nope")
    with pytest.raises(NuScenesLayoutError, match="unknown scene"):
        NuScenesSource(export, scenes=["scene-0001"])


def test_devkit_custom_split_resolves_export_samples(nusc):
    from nuscenes.utils.splits import get_scenes_of_split

    assert get_scenes_of_split("synth_val", nusc) == ["synth-0002"]


def _fingerprint(root: Path) -> dict[str, tuple[str, int]]:
    return {
        str(p.relative_to(root)): (hashlib.md5(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _set_writable(root: Path, writable: bool) -> None:
    for p in [root, *root.rglob("*")]:
        mode = p.stat().st_mode
        bits = stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH
        os.chmod(p, mode | stat.S_IWUSR if writable else mode & ~bits)


def test_read_only_copy_loads_and_nothing_changes(export, tmp_path):
    copy = tmp_path / "ro"
    shutil.copytree(export, copy)
    _set_writable(copy, False)
    try:
        before = _fingerprint(copy)
        frames = list(NuScenesSource(copy))
        assert len(frames) == 7 and all(f.cloud.num_points > 0 for f in frames)
        assert _fingerprint(copy) == before
        assert sorted(p.name for p in copy.iterdir()) == ["maps", "samples", "sweeps",
                                                          "v1.0-synth"]
    finally:
        _set_writable(copy, True)


def test_missing_table_is_a_clear_error(export, tmp_path):
    copy = tmp_path / "broken"
    shutil.copytree(export, copy)
    (copy / "v1.0-synth" / "sample.json").unlink()
    missing = r"v1\.0-synth: missing nuScenes table.*sample\.json"
    with pytest.raises(NuScenesLayoutError, match=missing):
        NuScenesSource(copy)
    with pytest.raises(NuScenesLayoutError, match="exactly one v1.0"):
        open_devkit(tmp_path)


def test_corrupt_table_is_a_clear_error(export, tmp_path):
    copy = tmp_path / "corrupt"
    shutil.copytree(export, copy)
    (copy / "v1.0-synth" / "scene.json").write_text("[{")
    with pytest.raises(NuScenesLayoutError, match=r"v1\.0-synth: the nuScenes devkit could not"):
        NuScenesSource(copy)


def test_missing_map_file_is_a_clear_error(export, tmp_path):
    copy = tmp_path / "nomap"
    shutil.copytree(export, copy)
    shutil.rmtree(copy / "maps")
    with pytest.raises(NuScenesLayoutError, match="map file .* does not exist"):
        NuScenesSource(copy)


def test_export_rejects_bad_scenes(tmp_path, scenes):
    with pytest.raises(ExportError, match="unique"):
        export_nuscenes([scenes[0], scenes[0]], tmp_path / "a")
    bad = make_scene("bad", keyframes=2)
    bad.keyframes[0].boxes.names[0] = "spaceship"
    with pytest.raises(ExportError, match="'spaceship' is not a nuScenes detection class"):
        export_nuscenes([bad], tmp_path / "b")
    export_nuscenes([scenes[1]], tmp_path / "c")
    with pytest.raises(ExportError, match="already exists"):
        export_nuscenes([scenes[1]], tmp_path / "c")
    with pytest.raises(ExportError, match="v1.0-"):
        export_nuscenes([scenes[1]], tmp_path / "d", version="synth")


def _simulator():
    """(simulate_scene, load_recipe) from mural.data.sim, or skip while it is not there."""
    import importlib

    found = {}
    for mod in ("mural.data.sim", "mural.data.sim.scene", "mural.data.sim.recipe"):
        try:
            m = importlib.import_module(mod)
        except ImportError:
            continue
        for fn in ("simulate_scene", "load_recipe"):
            found.setdefault(fn, getattr(m, fn, None))
            found[fn] = found[fn] or getattr(m, fn, None)
    if not (found.get("simulate_scene") and found.get("load_recipe")):
        pytest.skip("mural.data.sim has no simulate_scene/load_recipe yet")
    return found["simulate_scene"], found["load_recipe"]


def by_sweep(points: np.ndarray) -> np.ndarray:
    """Rows grouped by time_lag (newest first), keeping each sweep's own point order."""
    return points[np.argsort(np.round(points[:, 4], 4), kind="stable")]


def test_simulated_scene_round_trip(tmp_path):
    simulate_scene, load_recipe = _simulator()
    recipe = load_recipe("demo")
    seq = simulate_scene(recipe, seed=0, num_keyframes=3)
    export_nuscenes([seq], tmp_path)
    frames = list(NuScenesSource(tmp_path, sweeps=recipe.keyframes.sweeps_per_keyframe))
    assert len(frames) == len(seq.keyframes) == 3
    for orig, got in zip(seq.keyframes, frames, strict=True):
        assert got.cloud.num_points == orig.cloud.num_points
        np.testing.assert_allclose(got.cloud.points, orig.cloud.points, atol=1e-4)
        assert got.boxes.names == orig.boxes.names and got.attributes == orig.attributes
        a, b = got.boxes.data, orig.boxes.data
        np.testing.assert_allclose(a[:, :6], b[:, :6], atol=1e-4)
        np.testing.assert_allclose(angle_diff(a[:, 6], b[:, 6]), 0, atol=1e-5)
        # The devkit differentiates positions one keyframe apart; sim objects move at constant
        # velocity, so only microsecond timestamp rounding separates the two (1e-5 m/s seen).
        np.testing.assert_allclose(a[:, 7:], b[:, 7:], atol=1e-3)
        np.testing.assert_array_equal(got.num_lidar_pts, orig.num_lidar_pts)
