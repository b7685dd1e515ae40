"""Tests of mural.eval.metrics against the nuscenes-devkit's own numbers and evaluator."""

from __future__ import annotations

import json
import random
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from nuscenes import NuScenes
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.loaders import load_prediction
from nuscenes.eval.detection.data_classes import DetectionBox, DetectionConfig
from nuscenes.eval.detection.evaluate import DetectionEval
from nuscenes.eval.detection.tests import test_algo as devkit_test_algo
from pyquaternion import Quaternion

from mural.data.nuscenes import REQUIRED_TABLES
from mural.data.nuscenes_export import CLASS_TO_CATEGORY
from mural.eval.metrics import (
    MAX_BOXES_PER_SAMPLE,
    MetricsError,
    compute_metrics,
    default_attribute,
    evaluate,
    frames_to_eval_boxes,
    make_config,
    write_metrics,
    write_nuscenes_results,
)
from mural.types import NUSCENES_CLASSES, Boxes, Detections, Frame, PointCloud

SIZES = {  # (l, w, h) per class, roughly nuScenes means
    "car": (4.6, 1.9, 1.7),
    "truck": (6.9, 2.5, 2.8),
    "bus": (11.0, 2.9, 3.5),
    "trailer": (12.0, 2.9, 3.9),
    "construction_vehicle": (6.4, 2.8, 3.2),
    "pedestrian": (0.7, 0.7, 1.8),
    "motorcycle": (2.1, 0.8, 1.5),
    "bicycle": (1.7, 0.6, 1.3),
    "traffic_cone": (0.4, 0.4, 1.1),
    "barrier": (0.5, 2.5, 1.0),
}


def _pose(rng: np.random.Generator) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Quaternion(axis=[0, 0, 1], angle=rng.uniform(-np.pi, np.pi)).rotation_matrix
    pose[:3, 3] = [rng.uniform(-500, 500), rng.uniform(-500, 500), 0.0]
    return pose


def _frame(token: str, rng: np.random.Generator, classes=NUSCENES_CLASSES) -> Frame:
    """At most one object per class, on a 10 m grid within the smallest class range (30 m)."""
    rows, names = [], []
    cells = rng.permutation([(x, y) for x in (-20, -10, 0, 10, 20) for y in (-15, -5, 5, 15)])
    for name, (cx, cy) in zip(classes, cells, strict=False):
        length, width, height = SIZES[name]
        speed = 0.0 if rng.random() < 0.3 else rng.uniform(0.5, 8.0)
        heading = rng.uniform(-np.pi, np.pi)
        rows.append(
            [
                cx + rng.uniform(-1, 1),
                cy + rng.uniform(-1, 1),
                rng.uniform(-1.5, 0.5),
                length,
                width,
                height,
                heading,
                speed * np.cos(heading),
                speed * np.sin(heading),
            ]
        )
        names.append(name)
    boxes = Boxes(np.array(rows, np.float32), names)
    attrs = [
        default_attribute(n, float(np.hypot(r[7], r[8])))
        for n, r in zip(names, boxes.data, strict=True)
    ]
    return Frame(
        token=token,
        scene="scene-0",
        timestamp=0.0,
        cloud=PointCloud(np.zeros((0, 5), np.float32)),
        ego_pose=_pose(rng),
        boxes=boxes,
        attributes=attrs,
        num_lidar_pts=rng.integers(5, 200, len(names)),
    )


def _frames(n: int = 6, seed: int = 0) -> list[Frame]:
    rng = np.random.default_rng(seed)
    return [_frame(f"tok{i:03d}", rng) for i in range(n)]


def _as_detections(frame: Frame, shift: float = 0.0, drop: str | None = None) -> Detections:
    keep = [i for i, n in enumerate(frame.boxes.names) if n != drop]
    boxes = frame.boxes.data[keep].copy()
    boxes[:, 0] += shift
    labels = np.array([NUSCENES_CLASSES.index(frame.boxes.names[i]) for i in keep], np.int64)
    return Detections(boxes, np.ones(len(keep), np.float32), labels)


# ----------------------------------------------------------------------------- golden values


def test_devkit_golden_nd_score():
    """The devkit's test_algo.test_nd_score value through our compute_metrics core."""
    random.seed(42)
    np.random.seed(42)
    base = make_config()
    gt, pred = EvalBoxes(), EvalBoxes()
    for name in base.class_names:  # same generator calls, in the same order, as the devkit
        g, p = devkit_test_algo.TestAlgo._mock_results(30, 3, 25, name)
        for tok in g.sample_tokens:
            gt.add_boxes(tok, g[tok])
        for tok in p.sample_tokens:
            pred.add_boxes(tok, p[tok])
    # The devkit's test matches at 2 m for every threshold; one threshold of 2 m is the same.
    content = base.serialize() | {"dist_ths": [2.0]}
    metrics = compute_metrics(gt, pred, DetectionConfig.deserialize(content))
    assert metrics.nd_score == 0.08606662159639042
    assert metrics.num_frames == 30
    assert all(c.num_gt == 90 and c.num_pred == 750 for c in metrics.classes)


def test_perfect_predictions_score_one():
    frames = _frames()
    m = evaluate(frames, [_as_detections(f) for f in frames])
    assert m.mean_ap == pytest.approx(1.0, abs=1e-9)
    assert m.nd_score == pytest.approx(1.0, abs=1e-4)
    assert m.tp.trans == pytest.approx(0.0, abs=1e-5)
    assert m.tp.orient == pytest.approx(0.0, abs=1e-5)
    assert m.tp.vel == pytest.approx(0.0, abs=1e-5)
    assert m.tp.attr == 0.0
    assert np.isnan(m.by_class("traffic_cone").tp.attr)
    assert [c.num_gt for c in m.classes] == [len(frames)] * 10


def test_shifted_predictions_score_zero_ap():
    frames = _frames()
    m = evaluate(frames, [_as_detections(f, shift=5.0) for f in frames])
    assert m.mean_ap == 0.0
    assert all(c.ap == 0.0 for c in m.classes)
    # Shifting by 1.5 m: matched at 2 m and 4 m only, so AP 0.5 for every class.
    m = evaluate(frames, [_as_detections(f, shift=1.5) for f in frames])
    assert m.mean_ap == pytest.approx(0.5, abs=1e-9)
    assert m.tp.trans == pytest.approx(1.5, abs=1e-4)


def test_missing_class_counts_as_zero_in_mean():
    frames = _frames()
    m = evaluate(frames, [_as_detections(f, drop="bus") for f in frames])
    assert m.by_class("bus").ap == 0.0
    assert m.by_class("bus").num_pred == 0
    assert m.by_class("bus").tp.trans == 1.0  # the devkit's value for no matches
    assert m.mean_ap == pytest.approx(0.9, abs=1e-9)
    sub = evaluate(frames, [_as_detections(f, drop="bus") for f in frames], class_names=["car"])
    assert [c.name for c in sub.classes] == ["car"]
    assert sub.mean_ap == pytest.approx(1.0, abs=1e-9)


def test_class_without_ground_truth_scores_zero():
    rng = np.random.default_rng(3)
    frames = [_frame(f"t{i}", rng, classes=NUSCENES_CLASSES[:9]) for i in range(4)]
    m = evaluate(frames, [_as_detections(f) for f in frames])
    assert m.by_class("barrier").num_gt == 0
    assert m.by_class("barrier").ap == 0.0
    assert m.mean_ap == pytest.approx(0.9, abs=1e-9)


# ----------------------------------------------------------------------------- filtering


def test_range_and_zero_point_filters():
    frames = _frames(2)
    far = frames[0]
    data = far.boxes.data.copy()
    i_ped = far.boxes.names.index("pedestrian")
    i_car = far.boxes.names.index("car")
    data[i_ped, :2] = (41.0, 0.0)  # beyond the 40 m pedestrian range
    data[i_car, :2] = (0.0, 45.0)  # within the 50 m car range
    pts = far.num_lidar_pts.copy()
    pts[far.boxes.names.index("truck")] = 0
    frames[0] = replace(far, boxes=Boxes(data, far.boxes.names), num_lidar_pts=pts)
    dets = [_as_detections(f) for f in frames]
    m = evaluate(frames, dets)
    assert m.by_class("pedestrian").num_gt == 1 and m.by_class("pedestrian").num_pred == 1
    assert m.by_class("car").num_gt == 2
    assert m.by_class("truck").num_gt == 1  # zero points: dropped from GT only
    assert m.by_class("truck").num_pred == 2
    capped = evaluate(frames, dets, max_dist=32.0)
    assert capped.by_class("car").num_gt == 1 and capped.by_class("car").num_pred == 1
    assert dict(capped.class_range)["car"] == 32.0
    assert dict(capped.class_range)["traffic_cone"] == 30.0


def test_make_config_keeps_devkit_ranges():
    assert make_config().class_range["car"] == 50
    assert make_config(20).class_range == dict.fromkeys(NUSCENES_CLASSES, 20.0)
    with pytest.raises(MetricsError, match="max_dist"):
        make_config(-1.0)


def test_default_attribute_thresholds():
    assert default_attribute("car", 0.3) == "vehicle.moving"
    assert default_attribute("bus", 0.2) == "vehicle.parked"
    assert default_attribute("pedestrian", 1.0) == "pedestrian.moving"
    assert default_attribute("pedestrian", 0.0) == "pedestrian.standing"
    assert default_attribute("bicycle", 3.0) == "cycle.with_rider"
    assert default_attribute("motorcycle", 0.1) == "cycle.without_rider"
    assert default_attribute("barrier", 5.0) == ""


def test_gt_box_conversion_uses_nuscenes_size_order():
    frames = _frames(1)
    box = frames_to_eval_boxes(frames)[frames[0].token][0]
    row = frames[0].boxes.data[0]
    assert box.size == pytest.approx((row[4], row[3], row[5]))
    assert Quaternion(box.rotation).yaw_pitch_roll[0] == pytest.approx(row[6], abs=1e-6)
    assert box.num_pts == int(frames[0].num_lidar_pts[0])


def test_top_boxes_cap():
    frames = _frames(1)
    n = MAX_BOXES_PER_SAMPLE + 20
    rng = np.random.default_rng(1)
    boxes = np.tile(frames[0].boxes.data[:1], (n, 1))
    boxes[:, 0] = rng.uniform(-30, 30, n)
    scores = rng.random(n).astype(np.float32)
    det = Detections(boxes, scores, np.zeros(n, np.int64))
    m = evaluate(frames, [det])
    assert m.by_class("car").num_pred == MAX_BOXES_PER_SAMPLE


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda fr, de: (fr, de[:-1]), "Detections"),
        (lambda fr, de: ([fr[0], replace(fr[1], token=fr[0].token)], de), "unique"),
        (lambda fr, de: (fr, [replace(de[0], labels=de[0].labels + 20), de[1]]), "labels"),
        (lambda fr, de: (fr, [replace(de[0], scores=de[0].scores * np.nan), de[1]]), "NaN"),
        (
            lambda fr, de: (fr, [replace(de[0], class_names=("Car",) * 10), de[1]]),
            "not nuScenes detection names",
        ),
        (
            lambda fr, de: ([replace(fr[0], attributes=["x"]), fr[1]], de),
            "attributes",
        ),
    ],
)
def test_bad_input_raises_clear_errors(mutate, message):
    frames = _frames(2)
    dets = [_as_detections(f) for f in frames]
    frames, dets = mutate(frames, dets)
    with pytest.raises(MetricsError, match=message):
        evaluate(frames, dets)


def test_unknown_class_names_rejected():
    frames = _frames(1)
    with pytest.raises(MetricsError, match="class_names"):
        evaluate(frames, [_as_detections(frames[0])], class_names=["cyclist"])
    with pytest.raises(MetricsError, match="no frames"):
        evaluate([], [])


# ----------------------------------------------------------------------------- files


def test_write_metrics_is_strict_json(tmp_path: Path):
    frames = _frames(2)
    m = evaluate(frames, [_as_detections(f, shift=1.0) for f in frames])
    path = write_metrics(tmp_path / "out" / "metrics.json", m)
    data = json.loads(path.read_text())
    assert data["nd_score"] == pytest.approx(m.nd_score)
    assert data["classes"]["traffic_cone"]["tp"]["attr"] is None  # NaN -> null
    assert data["classes"]["car"]["num_gt"] == 2
    assert [p.name for p in path.parent.iterdir()] == ["metrics.json"]
    assert "NDS" in m.format_table() and "traffic_cone" in m.format_table()


def test_results_file_round_trips_through_devkit_loader(tmp_path: Path):
    frames = _frames(3)
    dets = [_as_detections(f, shift=0.7) for f in frames]
    path = write_nuscenes_results(tmp_path / "results.json", frames, dets)
    loaded, meta = load_prediction(str(path), 500, DetectionBox)
    assert meta["use_lidar"] and not meta["use_camera"]
    for frame, det in zip(frames, dets, strict=True):
        rot, trans = frame.ego_pose[:3, :3], frame.ego_pose[:3, 3]
        got = loaded[frame.token]
        assert len(got) == len(det)
        for box, row in zip(got, det.boxes, strict=True):
            centre = rot.T @ (np.array(box.translation) - trans)
            assert centre == pytest.approx(row[:3], abs=1e-4)
            assert box.size == pytest.approx((row[4], row[3], row[5]))  # nuScenes (w, l, h)
            yaw = (Quaternion(matrix=rot).inverse * Quaternion(box.rotation)).yaw_pitch_roll[0]
            assert np.cos(yaw - row[6]) == pytest.approx(1.0, abs=1e-9)
            vel = rot.T @ np.array([*box.velocity, 0.0])
            assert vel[:2] == pytest.approx(row[7:9], abs=1e-4)


# ----------------------------------------------------------------------------- full devkit run

_CATEGORIES = CLASS_TO_CATEGORY
_ATTRIBUTES = [
    "vehicle.moving",
    "vehicle.parked",
    "pedestrian.moving",
    "pedestrian.standing",
    "cycle.with_rider",
    "cycle.without_rider",
]


def _write_tables(root: Path, version: str, scenes: list[list[dict]]) -> None:
    """A minimal nuScenes database: scenes of keyframes, each a pose and global annotations.

    Objects move linearly so that the devkit's finite-difference velocities are exact.
    """
    t: dict[str, list[dict]] = {k: [] for k in REQUIRED_TABLES}
    t["category"] = [
        {"token": f"cat-{n}", "name": c, "description": "", "index": i}
        for i, (n, c) in enumerate(_CATEGORIES.items())
    ]
    t["attribute"] = [{"token": f"attr-{a}", "name": a, "description": ""} for a in _ATTRIBUTES]
    t["visibility"] = [{"token": "4", "level": "v80-100", "description": ""}]
    t["sensor"] = [{"token": "lidar", "channel": "LIDAR_TOP", "modality": "lidar"}]
    t["calibrated_sensor"] = [
        {
            "token": "cs",
            "sensor_token": "lidar",
            "translation": [0, 0, 0],
            "rotation": [1, 0, 0, 0],
            "camera_intrinsic": [],
        }
    ]
    t["log"] = [
        {
            "token": "log",
            "logfile": "",
            "vehicle": "sim",
            "date_captured": "2024-01-01",
            "location": "sim",
        }
    ]
    t["map"] = [
        {
            "token": "map",
            "log_tokens": ["log"],
            "category": "semantic_prior",
            "filename": "maps/map.png",
        }
    ]
    instances: dict[str, list[dict]] = {}
    for s, samples in enumerate(scenes):
        toks = [smp["token"] for smp in samples]
        t["scene"].append(
            {
                "token": f"scene-{s}",
                "name": f"sim-{s:04d}",
                "description": "",
                "log_token": "log",
                "nbr_samples": len(toks),
                "first_sample_token": toks[0],
                "last_sample_token": toks[-1],
            }
        )
        for k, smp in enumerate(samples):
            tok, pose = smp["token"], smp["pose"]
            prev, nxt = (toks[k - 1] if k else ""), (toks[k + 1] if k + 1 < len(toks) else "")
            stamp = int(round(smp["time"] * 1e6))
            t["sample"].append(
                {
                    "token": tok,
                    "timestamp": stamp,
                    "scene_token": f"scene-{s}",
                    "prev": prev,
                    "next": nxt,
                }
            )
            t["ego_pose"].append(
                {
                    "token": f"ep-{tok}",
                    "timestamp": stamp,
                    "translation": pose[:3, 3].tolist(),
                    "rotation": list(Quaternion(matrix=pose[:3, :3]).elements),
                }
            )
            t["sample_data"].append(
                {
                    "token": f"sd-{tok}",
                    "sample_token": tok,
                    "ego_pose_token": f"ep-{tok}",
                    "calibrated_sensor_token": "cs",
                    "timestamp": stamp,
                    "fileformat": "pcd",
                    "is_key_frame": True,
                    "height": 0,
                    "width": 0,
                    "filename": "",
                    "prev": f"sd-{prev}" if prev else "",
                    "next": f"sd-{nxt}" if nxt else "",
                }
            )
            for ann in smp["anns"]:
                instances.setdefault(ann["instance"], []).append(ann | {"sample_token": tok})
    for inst, anns in instances.items():
        toks = [f"ann-{inst}-{i}" for i in range(len(anns))]
        t["instance"].append(
            {
                "token": inst,
                "category_token": f"cat-{anns[0]['name']}",
                "nbr_annotations": len(anns),
                "first_annotation_token": toks[0],
                "last_annotation_token": toks[-1],
            }
        )
        for i, ann in enumerate(anns):
            t["sample_annotation"].append(
                {
                    "token": toks[i],
                    "sample_token": ann["sample_token"],
                    "instance_token": inst,
                    "visibility_token": "4",
                    "translation": ann["translation"],
                    "size": ann["size"],
                    "rotation": ann["rotation"],
                    "num_lidar_pts": ann["num_pts"],
                    "num_radar_pts": 0,
                    "attribute_tokens": [f"attr-{ann['attr']}"] if ann["attr"] else [],
                    "prev": toks[i - 1] if i else "",
                    "next": toks[i + 1] if i + 1 < len(anns) else "",
                }
            )
    (root / version).mkdir(parents=True)
    for name, rows in t.items():
        (root / version / f"{name}.json").write_text(json.dumps(rows))
    (root / "maps").mkdir()
    (root / "maps" / "map.png").write_bytes(b"")  # the devkit only checks that it exists


def _simulate_scenes(rng: np.random.Generator, n_scenes=2, n_samples=5) -> list[list[dict]]:
    scenes = []
    for s in range(n_scenes):
        objs = []
        for i, name in enumerate(NUSCENES_CLASSES * 2):
            speed = (
                0.0
                if name in ("traffic_cone", "barrier") or rng.random() < 0.3
                else (rng.uniform(0.5, 6.0))
            )
            heading = rng.uniform(-np.pi, np.pi)
            objs.append(
                {
                    "instance": f"inst-{s}-{i}",
                    "name": name,
                    "heading": heading,
                    "start": np.array(
                        [rng.uniform(-45, 45), rng.uniform(-45, 45), rng.uniform(-1, 1)]
                    ),
                    "vel": speed * np.array([np.cos(heading), np.sin(heading), 0.0]),
                    "size": list(SIZES[name][1::-1] + SIZES[name][2:]),  # (w, l, h)
                    "attr": default_attribute(name, speed),
                }
            )
        ego0, ego_yaw = np.array([rng.uniform(-300, 300), rng.uniform(-300, 300), 0.0]), 0.3 * s
        samples = []
        for k in range(n_samples):
            time = 1000.0 * s + 0.5 * k
            pose = np.eye(4)
            pose[:3, :3] = Quaternion(axis=[0, 0, 1], angle=ego_yaw + 0.05 * k).rotation_matrix
            pose[:3, 3] = ego0 + [3.0 * k, 1.0 * k, 0.0]
            anns = []
            for o in objs:
                local = o["start"] + o["vel"] * 0.5 * k
                anns.append(
                    {
                        "instance": o["instance"],
                        "name": o["name"],
                        "size": o["size"],
                        "translation": (pose[:3, :3] @ local + pose[:3, 3]).tolist(),
                        "rotation": list(
                            (
                                Quaternion(matrix=pose[:3, :3])
                                * Quaternion(axis=[0, 0, 1], angle=o["heading"])
                            ).elements
                        ),
                        "num_pts": int(rng.integers(0, 3) and rng.integers(1, 100)),
                        "attr": o["attr"],
                    }
                )
            samples.append({"token": f"s{s}-{k}", "time": time, "pose": pose, "anns": anns})
        scenes.append(samples)
    return scenes


def _load_frames(nusc: NuScenes) -> list[Frame]:
    """Frames from the database: annotations moved to the ego frame, devkit velocities."""
    frames = []
    for sample in nusc.sample:
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        q_ego = Quaternion(ep["rotation"])
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = q_ego.rotation_matrix, ep["translation"]
        rows, names, attrs, pts = [], [], [], []
        for tok in sample["anns"]:
            ann = nusc.get("sample_annotation", tok)
            centre = q_ego.inverse.rotate(np.array(ann["translation"]) - pose[:3, 3])
            yaw = (q_ego.inverse * Quaternion(ann["rotation"])).yaw_pitch_roll[0]
            vel = q_ego.inverse.rotate(nusc.box_velocity(tok))
            w, length, h = ann["size"]
            rows.append([*centre, length, w, h, yaw, vel[0], vel[1]])
            names.append(next(k for k, v in _CATEGORIES.items() if v == ann["category_name"]))
            attrs.append(
                nusc.get("attribute", ann["attribute_tokens"][0])["name"]
                if ann["attribute_tokens"]
                else ""
            )
            pts.append(ann["num_lidar_pts"])
        frames.append(
            Frame(
                token=sample["token"],
                scene=sample["scene_token"],
                timestamp=sample["timestamp"] * 1e-6,
                cloud=PointCloud(np.zeros((0, 5), np.float32)),
                ego_pose=pose,
                boxes=Boxes(np.array(rows, np.float32), names),
                attributes=attrs,
                num_lidar_pts=np.array(pts, np.int64),
            )
        )
    return frames


def _perturbed(frame: Frame, rng: np.random.Generator) -> Detections:
    """Noisy copies of most GT boxes plus a few false positives."""
    data = frame.boxes.data
    keep = rng.random(len(data)) < 0.85
    boxes = data[keep].copy()
    boxes[:, :2] += rng.normal(0, 0.6, (len(boxes), 2))
    boxes[:, 3:6] *= rng.uniform(0.8, 1.2, (len(boxes), 3))
    boxes[:, 6] += rng.normal(0, 0.3, len(boxes))
    boxes[:, 7:9] += rng.normal(0, 0.5, (len(boxes), 2))
    labels = np.array(
        [NUSCENES_CLASSES.index(n) for n, k in zip(frame.boxes.names, keep, strict=True) if k]
    )
    fp = boxes[: len(boxes) // 4].copy()
    fp[:, :2] = rng.uniform(-45, 45, (len(fp), 2))
    boxes = np.concatenate([boxes, fp])
    labels = np.concatenate([labels, labels[: len(fp)]]).astype(np.int64)
    return Detections(boxes, rng.random(len(boxes)).astype(np.float32), labels)


def test_matches_full_devkit_detection_eval(tmp_path: Path):
    """Our evaluate() equals DetectionEval on the same scenes in the nuScenes layout."""
    rng = np.random.default_rng(7)
    version = "v1.0-sim"
    _write_tables(tmp_path, version, _simulate_scenes(rng))
    # A custom split: the devkit reads <dataroot>/<version>/splits.json for unknown names.
    (tmp_path / version / "splits.json").write_text(
        json.dumps({"sim_val": ["sim-0000", "sim-0001"]})
    )
    nusc = NuScenes(version=version, dataroot=str(tmp_path), verbose=False)
    frames = _load_frames(nusc)
    dets = [_perturbed(f, rng) for f in frames]
    results = write_nuscenes_results(tmp_path / "results.json", frames, dets)

    cfg = make_config()
    devkit = DetectionEval(
        nusc, cfg, str(results), "sim_val", str(tmp_path / "eval"), verbose=False
    )
    ref, _ = devkit.evaluate()
    ours = evaluate(frames, dets)

    assert 0.1 < ours.mean_ap < 0.9  # a non-trivial operating point
    # Residual differences (about 6e-7 in the TP errors here) are the float32 rounding of our
    # ego-frame Boxes; the devkit keeps the database's float64 global values.
    assert ours.mean_ap == pytest.approx(ref.mean_ap, abs=1e-6)
    assert ours.nd_score == pytest.approx(ref.nd_score, abs=1e-6)
    for c in ours.classes:
        assert c.ap == pytest.approx(ref.mean_dist_aps[c.name], abs=1e-6), c.name
        for metric, value in zip(
            ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err"),
            (c.tp.trans, c.tp.scale, c.tp.orient, c.tp.vel, c.tp.attr),
            strict=True,
        ):
            assert value == pytest.approx(
                ref.get_label_tp(c.name, metric), abs=1e-6, nan_ok=True
            ), (c.name, metric)
        assert c.num_gt == sum(b.detection_name == c.name for b in devkit.gt_boxes.all)
        assert c.num_pred == sum(b.detection_name == c.name for b in devkit.pred_boxes.all)


def _as_sweep_sequences(scenes: list[list[dict]], rng: np.random.Generator) -> list:
    """The simulated scenes as SweepSequences (ego-frame Frames), one sweep per keyframe."""
    from mural.data.records import Sweep, SweepSequence

    out = []
    for s, samples in enumerate(scenes):
        sweeps, frames = [], []
        for smp in samples:
            pose = smp["pose"]
            q_inv = Quaternion(matrix=pose[:3, :3]).inverse
            rows = []
            for a in smp["anns"]:
                centre = q_inv.rotate(np.array(a["translation"]) - pose[:3, 3])
                yaw = (q_inv * Quaternion(a["rotation"])).yaw_pitch_roll[0]
                w, length, h = a["size"]
                rows.append([*centre, length, w, h, yaw, 0.0, 0.0])  # the devkit derives velocity
            anns = smp["anns"]
            frames.append(
                Frame(
                    token=smp["token"],
                    scene=f"sim-{s:04d}",
                    timestamp=smp["time"],
                    cloud=PointCloud(np.zeros((0, 5), np.float32)),
                    ego_pose=pose,
                    boxes=Boxes(np.array(rows, np.float32), [a["name"] for a in anns]),
                    attributes=[a["attr"] for a in anns],
                    num_lidar_pts=np.array([a["num_pts"] for a in anns], np.int64),
                    instance_ids=[a["instance"] for a in anns],
                )
            )
            pts = rng.uniform(-20, 20, (16, 5)).astype(np.float32)
            sweeps.append(Sweep(points=pts, timestamp=smp["time"], ego_pose=pose))
        out.append(SweepSequence(f"sim-{s:04d}", sweeps, list(range(len(sweeps))), frames))
    return out


def test_matches_devkit_on_exported_scenes(tmp_path: Path):
    """Same comparison through our nuScenes exporter and loader (mural.data.nuscenes*)."""
    export = pytest.importorskip("mural.data.nuscenes_export")
    loader = pytest.importorskip("mural.data.nuscenes")
    rng = np.random.default_rng(11)
    seqs = _as_sweep_sequences(_simulate_scenes(rng), rng)
    names = [s.name for s in seqs]
    export.export_nuscenes(seqs, tmp_path, version="v1.0-synth", splits={"val": names})
    source = loader.load_nuscenes(tmp_path, "v1.0-synth", scenes="val", sweeps=1)
    frames = list(source)
    dets = [_perturbed(f, rng) for f in frames]
    results = write_nuscenes_results(tmp_path / "results.json", frames, dets)

    devkit = DetectionEval(
        source.nusc, make_config(), str(results), "synth_val", str(tmp_path / "eval"), verbose=False
    )
    ref, _ = devkit.evaluate()
    ours = evaluate(frames, dets)
    assert 0.1 < ours.mean_ap < 0.9
    assert ours.mean_ap == pytest.approx(ref.mean_ap, abs=1e-6)
    assert ours.nd_score == pytest.approx(ref.nd_score, abs=1e-6)
    for c in ours.classes:
        assert c.ap == pytest.approx(ref.mean_dist_aps[c.name], abs=1e-6), c.name
        assert c.tp.vel == pytest.approx(ref.get_label_tp(c.name, "vel_err"), abs=1e-6, nan_ok=True)
