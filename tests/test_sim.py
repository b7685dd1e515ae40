"""Tests of the LiDAR simulator (mural.data.sim): determinism, annotations, geometry, recipes."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest

from mural.data.sim.geometry import (
    invert_pose,
    points_in_boxes,
    points_in_boxes_mask,
    pose_from_xyz_yaw,
    transform_points,
)
from mural.data.sim.lidar import GROUND, Lidar
from mural.data.sim.recipe import Recipe, RecipeError, load_recipe, recipe_from_dict, recipe_seeds
from mural.data.sim.scene import generate_world, iter_frames, simulate_scene
from mural.data.sim.world import (
    CLASS_MEAN_SIZE,
    DISTRACTORS,
    Motion,
    RoadLayout,
    World,
    make_distractor,
    make_target,
)
from mural.types import NUSCENES_CLASSES


def small(recipe: Recipe, beams: int = 16, steps: int = 400, k: int = 3, interval: int = 3,
          **sensor: float) -> Recipe:  # fmt: skip
    """A cheap variant of a recipe: fewer rays and sweeps, same world distribution."""
    s = recipe.sensor.model_copy(update={"beams": beams, "azimuth_steps": steps, **sensor})
    kf = recipe.keyframes.model_copy(update={"sweeps_per_keyframe": k, "keyframe_interval": interval})
    return recipe.model_copy(update={"sensor": s, "keyframes": kf})


@pytest.fixture(scope="module")
def demo() -> Recipe:
    return small(load_recipe("demo"))


@pytest.fixture(scope="module")
def train_frames():
    rec = small(load_recipe("train"), beams=16, steps=360, k=3, interval=4)
    return list(iter_frames(rec, recipe_seeds(rec, 4), num_keyframes=2))


@pytest.fixture(scope="module")
def demo_seq(demo):
    return simulate_scene(demo, seed=3, num_keyframes=3)


def test_same_seed_same_points_bit_for_bit(demo, demo_seq):
    again = simulate_scene(demo, seed=3, num_keyframes=3)
    assert len(again.sweeps) == len(demo_seq.sweeps)
    for a, b in zip(again.sweeps, demo_seq.sweeps, strict=True):
        assert a.points.tobytes() == b.points.tobytes()
        assert np.array_equal(a.ego_pose, b.ego_pose)
    for a, b in zip(again.keyframes, demo_seq.keyframes, strict=True):
        assert a.cloud.points.tobytes() == b.cloud.points.tobytes()
        assert a.boxes.data.tobytes() == b.boxes.data.tobytes()
    other = simulate_scene(demo, seed=4, num_keyframes=1)
    assert other.keyframes[0].cloud.points.shape != demo_seq.keyframes[0].cloud.points.shape or (
        other.keyframes[0].cloud.points.tobytes() != demo_seq.keyframes[0].cloud.points.tobytes()
    )


def test_keyframe_layout_and_tokens(demo, demo_seq):
    k, interval = demo.keyframes.sweeps_per_keyframe, demo.keyframes.keyframe_interval
    assert demo_seq.keyframe_indices == [k - 1 + i * interval for i in range(3)]
    assert len(demo_seq.sweeps) == demo_seq.keyframe_indices[-1] + 1
    tokens = [f.token for f in demo_seq.keyframes]
    assert len(set(tokens)) == 3 and all(t.startswith(demo_seq.name) for t in tokens)
    for idx, f in zip(demo_seq.keyframe_indices, demo_seq.keyframes, strict=True):
        assert f.timestamp == demo_seq.sweeps[idx].timestamp
        assert np.array_equal(f.ego_pose, demo_seq.sweeps[idx].ego_pose)
        assert f.scene == demo_seq.name


def test_sweep_points_columns(demo_seq):
    sw = demo_seq.sweeps[0]
    assert sw.points.dtype == np.float32 and sw.points.shape[1] == 5
    assert sw.points[:, 3].min() >= 0 and sw.points[:, 3].max() <= 255
    rings = np.unique(sw.points[:, 4])
    assert rings.min() >= 0 and rings.max() <= 15 and np.all(rings == np.round(rings))
    # the road is a plane 1.84 m below the sensor: many points lie there
    assert np.mean(np.abs(sw.points[:, 2] + 1.84) < 0.1) > 0.3


def test_merged_cloud_time_lag_and_columns(demo, demo_seq):
    k = demo.keyframes.sweeps_per_keyframe
    for idx, f in zip(demo_seq.keyframe_indices, demo_seq.keyframes, strict=True):
        pts = f.cloud.points
        assert pts.shape[1] == 5 and pts.dtype == np.float32
        lags = pts[:, 4]
        assert lags.min() >= 0 and lags.max() <= (k - 1) / demo.sensor.rate_hz + 1e-5
        assert len(np.unique(np.round(lags, 4))) == k
        # the newest sweep is the keyframe's own sweep, in its own frame, unchanged
        own = pts[lags == 0]
        assert np.allclose(own[:, :4], demo_seq.sweeps[idx].points[:, :4], atol=1e-4)
        older = pts[lags > 0]
        prev = demo_seq.sweeps[idx - 1]
        rel = invert_pose(f.ego_pose) @ prev.ego_pose
        expect = transform_points(rel, prev.points[:, :3].astype(np.float64))
        got = older[np.isclose(older[:, 4], 1 / demo.sensor.rate_hz, atol=1e-5)]
        assert np.allclose(got[:, :3], expect, atol=1e-4)


def _brute_force_counts(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    # projections on each box's axes, all boxes at once: independent of geometry.py
    d = points[None, :, :3] - boxes[:, None, :3]
    ax = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], 1)
    along = np.einsum("mnk,mk->mn", d[..., :2], ax)
    across = np.einsum("mnk,mk->mn", d[..., :2], np.stack([-ax[:, 1], ax[:, 0]], 1))
    inside = (np.abs(along) <= boxes[:, 3:4] / 2) & (np.abs(across) <= boxes[:, 4:5] / 2)
    inside &= np.abs(d[..., 2]) <= boxes[:, 5:6] / 2
    return inside.sum(1)


def test_num_lidar_pts_equals_recount(demo_seq):
    f = demo_seq.keyframes[-1]
    assert len(f.boxes) > 3 and f.num_lidar_pts.sum() > 0
    recount = _brute_force_counts(f.cloud.points.astype(np.float64), f.boxes.data.astype(np.float64))
    assert np.array_equal(f.num_lidar_pts, recount)


def test_annotations_consistent(train_frames):
    for f in train_frames:
        n = len(f.boxes)
        assert len(f.attributes) == len(f.instance_ids) == len(f.num_lidar_pts) == n
        assert len(f.visibility) == n
        assert np.all((f.visibility >= 0) & (f.visibility <= 1))
        assert len(set(f.instance_ids)) == n
        assert np.all(np.hypot(f.boxes.data[:, 0], f.boxes.data[:, 1]) <= 70.0 + 1e-3)
        for name, attr in zip(f.boxes.names, f.attributes, strict=True):
            if name in ("traffic_cone", "barrier"):
                assert attr == ""
            elif name in ("bicycle", "motorcycle"):
                assert attr.startswith("cycle.")
            elif name == "pedestrian":
                assert attr in ("pedestrian.moving", "pedestrian.standing")
            else:
                assert attr in ("vehicle.moving", "vehicle.parked", "vehicle.stopped")
    # boxes with no points are kept (the evaluation filters them, as nuScenes does)
    assert any((f.num_lidar_pts == 0).any() for f in train_frames)
    assert any((f.num_lidar_pts > 50).any() for f in train_frames)


def test_all_ten_classes_appear(train_frames):
    seen = {n for f in train_frames for n in f.boxes.names}
    assert seen == set(NUSCENES_CLASSES)


def test_box_sizes_near_class_means(train_frames):
    sizes = defaultdict(list)
    for f in train_frames:
        for name, box in zip(f.boxes.names, f.boxes.data, strict=True):
            sizes[name].append(box[3:6])
    for name, rows in sizes.items():
        got = np.mean(rows, axis=0)
        mean = np.array(CLASS_MEAN_SIZE[name])
        tol = np.array([0.15, 0.15, 0.15 if name not in ("bicycle", "motorcycle") else 0.35])
        assert np.all(np.abs(got / mean - 1) <= tol), (name, got, mean)
    # and sizes vary from object to object
    assert np.std(np.array(sizes["car"])[:, 0]) > 0.05


def test_moving_objects_follow_their_velocity(demo, demo_seq):
    a, b = demo_seq.keyframes[0], demo_seq.keyframes[1]
    dt = b.timestamp - a.timestamp

    def world(f):
        out = {}
        for iid, box, attr in zip(f.instance_ids, f.boxes.data, f.attributes, strict=True):
            p = transform_points(f.ego_pose, box[None, :3].astype(np.float64))[0]
            v = f.ego_pose[:2, :2] @ box[7:9]
            out[iid] = (p, v, attr)
        return out

    wa, wb = world(a), world(b)
    checked = 0
    for iid, (pa, va, attr) in wa.items():
        if iid not in wb or not attr.endswith(".moving"):
            continue
        pb, vb, attr_b = wb[iid]
        if np.allclose(va, vb, atol=1e-4):  # constant velocity over the interval
            assert np.allclose(pb[:2], pa[:2] + va * dt, atol=0.02), iid
            assert np.linalg.norm(va) > 0.3
            checked += 1
    assert checked >= 2


def test_velocity_is_world_velocity_in_ego_axes():
    road = RoadLayout(-100, 100, 9.0, 3.0, 3.5, 2)
    car = make_target(0, "car", CLASS_MEAN_SIZE["car"], Motion(10.0, 0.0, 0.0, 5.0, 0.0), "moving")
    world = World(road, [car])
    from mural.data.sim.scene import _boxes_in_ego

    pose = pose_from_xyz_yaw(0.0, 0.0, 1.84, np.pi / 2)  # ego facing +y
    box = _boxes_in_ego(world.objects, 0.0, pose)[0]
    # the car is 10 m to the ego's right, driving (in ego axes) to its right, i.e. -y
    assert np.allclose(box[:2], [0.0, -10.0], atol=1e-9)
    assert np.allclose(box[7:9], [0.0, -5.0], atol=1e-9)
    assert np.isclose(box[6], -np.pi / 2) and np.isclose(box[2], 1.7 / 2 - 1.84)


def _occlusion_world(with_wall: bool) -> World:
    road = RoadLayout(-100, 100, 9.0, 3.0, 3.5, 2)
    car = make_target(0, "car", CLASS_MEAN_SIZE["car"], Motion(25.0, 0.0, 0.0), "parked")
    objs = [car]
    if with_wall:
        objs.append(make_distractor(1, "facade", 15.0, 0.0, np.pi / 2, 6.0, 0.3, length=30.0))
    return World(road, objs)


def test_wall_occludes_objects_behind_it():
    lidar = Lidar(load_recipe("train").sensor.model_copy(update={"dropout": 0.0}))
    pose = pose_from_xyz_yaw(0.0, 0.0, 1.84, 0.0)
    rng = np.random.default_rng(0)
    open_scan = lidar.cast(_occlusion_world(False).cast_scene(0.0), pose, rng)
    assert (open_scan.point_object == 0).sum() > 20  # the car is seen without the wall
    walled = _occlusion_world(True)
    scan = lidar.cast(walled.cast_scene(0.0), pose, rng)
    assert (scan.point_object == 0).sum() == 0
    assert (scan.point_object == 1).sum() > 20
    # nothing at all behind the wall, within its span
    behind = (scan.points[:, 0] > 15.5) & (np.abs(scan.points[:, 1]) < 10)
    assert behind.sum() == 0
    assert ((open_scan.points[:, 0] > 15.5) & (np.abs(open_scan.points[:, 1]) < 10)).sum() > 0
    # ground points stop at the wall too
    assert (scan.point_object == GROUND).sum() < (open_scan.point_object == GROUND).sum()


def test_poles_exist_and_carry_no_box():
    rec = load_recipe("train")
    world, _ = generate_world(rec, seed=1, duration=2.0)
    poles = [o for o in world.objects if o.kind in ("pole", "lamppost", "sign_post")]
    assert len(poles) >= 3
    assert {o.kind for o in world.objects if not o.is_target} <= set(DISTRACTORS)
    assert any(o.kind == "tree" for o in world.objects)
    assert any(o.kind == "facade" for o in world.objects)
    short = [o for o in poles if o.kind == "pole"]
    assert short and all(1.0 <= o.size[2] <= 2.5 for o in short)  # pedestrian-like height


def test_poles_get_points_but_no_boxes(demo_seq, demo):
    world, _ = generate_world(demo, seed=3, duration=1.0)
    pole_xy = np.array([[o.motion.x, o.motion.y] for o in world.objects if not o.is_target
                        and o.kind != "facade"])  # fmt: skip
    f = demo_seq.keyframes[0]
    centres = transform_points(f.ego_pose, f.boxes.data[:, :3].astype(np.float64))[:, :2]
    gaps = np.hypot(*(centres[:, None, :] - pole_xy[None]).transpose(2, 0, 1))
    assert gaps.min() > 0.2
    assert not set(f.boxes.names) & set(DISTRACTORS)


def test_iter_frames_matches_simulate_scene_when_sweeps_are_skipped():
    rec = small(load_recipe("demo"), beams=8, steps=200, k=2, interval=5)
    seq = simulate_scene(rec, seed=7, num_keyframes=2)
    frames = list(iter_frames(rec, [7], num_keyframes=2))
    assert len(seq.sweeps) == 2 + 5
    for a, b in zip(seq.keyframes, frames, strict=True):
        assert a.token == b.token
        assert a.cloud.points.tobytes() == b.cloud.points.tobytes()
        assert np.array_equal(a.num_lidar_pts, b.num_lidar_pts)


def test_points_in_boxes_rotated():
    boxes = np.array([[0, 0, 0, 4, 2, 2, np.pi / 2, 0, 0], [10, 0, 0, 1, 1, 1, 0, 0, 0]], float)
    pts = np.array([[0, 1.9, 0], [1.9, 0, 0], [0, 0, 0.99], [0, 0, 1.01], [10.4, 0.4, 0.4]])
    mask = points_in_boxes_mask(pts, boxes)
    assert mask.tolist() == [[True, False, True, False, False], [False, False, False, False, True]]
    assert points_in_boxes(pts, boxes).tolist() == [2, 1]
    rng = np.random.default_rng(0)
    many = rng.uniform(-6, 12, (5000, 3))
    assert np.array_equal(points_in_boxes(many, boxes), _brute_force_counts(many, boxes))
    assert points_in_boxes(np.zeros((0, 3)), boxes).tolist() == [0, 0]
    assert points_in_boxes(pts, np.zeros((0, 9))).shape == (0,)
    with pytest.raises(ValueError, match="boxes"):
        points_in_boxes(pts, boxes[:, :5])


def test_named_recipes_load_and_share_a_distribution():
    train, val, demo = load_recipe("train"), load_recipe("val"), load_recipe("demo")
    assert train.model_dump(exclude={"name", "first_seed"}) == val.model_dump(
        exclude={"name", "first_seed"}
    )
    assert set(recipe_seeds(train, 100)).isdisjoint(recipe_seeds(val, 100))
    assert demo.sensor.beams * demo.sensor.azimuth_steps < train.sensor.beams * 1100
    assert train.sensor.beams == 32 and train.sensor.elevation_min_deg == -30.67


def test_a_folder_named_like_a_recipe_does_not_hide_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "demo").mkdir()  # as `mural demo --out demo` leaves it
    assert load_recipe("demo").name == "demo"
    (tmp_path / "mine").write_text("name: mine\n")  # a file by a name is read, suffix or not
    assert load_recipe("mine").name == "mine"


def test_recipe_rejects_unknown_key(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("name: x\nroad:\n  lanes_per_direction: 2\n  colour: red\n")
    with pytest.raises(RecipeError, match=r"road\.colour: unknown key") as err:
        load_recipe(str(path))
    assert "bad.yaml" in str(err.value)


def test_recipe_rejects_negative_speed():
    with pytest.raises(RecipeError, match=r"behaviour\.vehicle_speed\.min.*-3"):
        recipe_from_dict({"behaviour": {"vehicle_speed": {"min": -3, "max": 5}}})
    with pytest.raises(RecipeError, match="max"):
        recipe_from_dict({"ego": {"speed": {"min": 5, "max": 2}}})
    with pytest.raises(RecipeError, match="vehicle_parked_fraction"):
        recipe_from_dict({"behaviour": {"vehicle_parked_fraction": 0.8,
                                        "vehicle_stopped_fraction": 0.5}})  # fmt: skip
    with pytest.raises(RecipeError, match="unknown recipe 'nope'"):
        load_recipe("nope")


# ---------------------------------------------------------------- speed-ups keep results


def test_ray_preselection_changes_no_return():
    """Casting only the rays the span/top test lets through equals casting every ray."""
    from dataclasses import replace

    from mural.data.sim.lidar import CastScene

    rec = load_recipe("train")
    world, ego = generate_world(rec, seed=2, duration=1.0)
    lidar = Lidar(rec.sensor.model_copy(update={"beams": 16, "azimuth_steps": 500}))
    for t in (0.0, 0.5):
        pose = ego.pose_at(t)
        scene = world.cast_scene(t, pose[:2, 3], rec.sensor.max_range)
        assert all(layer.spans is not None and layer.tops is not None for layer in scene.layers)
        every = CastScene([replace(layer, spans=None, tops=None) for layer in scene.layers],
                          scene.object_reflectivity, scene.ground_reflectivity)  # fmt: skip
        a = lidar.cast(scene, pose, np.random.default_rng(5))
        b = lidar.cast(every, pose, np.random.default_rng(5))
        assert a.points.tobytes() == b.points.tobytes()
        assert np.array_equal(a.ray_object, b.ray_object)
        assert np.array_equal(a.ray_range, b.ray_range)
        assert (a.point_object >= 0).sum() > 100  # objects were hit, not just the ground


def test_embree_mesh_matches_trimesh_intersector():
    import trimesh
    from trimesh import util
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    from mural.data.sim.lidar import EmbreeMesh

    rng = np.random.default_rng(3)
    parts = [trimesh.creation.box(extents=rng.uniform(0.5, 4, 3)) for _ in range(30)]
    for p in parts:
        p.apply_translation(rng.uniform(-30, 30, 3))
    mesh = trimesh.util.concatenate(parts)
    origin = np.array([0.3, -0.2, 1.8])
    dirs = rng.normal(size=(4000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ref = RayMeshIntersector(mesh).intersects_first(np.broadcast_to(origin, dirs.shape), dirs)
    unit = util.unitize(np.array(dirs, dtype=np.float32)).astype(np.float32)
    got = EmbreeMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)).first(
        origin.astype(np.float32), unit
    )
    assert (ref >= 0).sum() > 100
    assert np.array_equal(got, ref)


def test_points_in_boxes_float32_cloud_near_box_faces():
    rng = np.random.default_rng(4)
    boxes = np.column_stack([rng.uniform(-40, 40, (30, 2)), rng.uniform(-1, 0, 30),
                             rng.uniform(0.3, 6, (30, 3)), rng.uniform(-np.pi, np.pi, 30),
                             np.zeros((30, 2))])  # fmt: skip
    # points spread over the boxes and their surroundings, many right at their faces
    centre = boxes[rng.integers(0, 30, 40000)]
    local = rng.uniform(-0.6, 0.6, (40000, 3)) * centre[:, 3:6]
    c, s = np.cos(centre[:, 6]), np.sin(centre[:, 6])
    pts = np.column_stack([centre[:, 0] + c * local[:, 0] - s * local[:, 1],
                           centre[:, 1] + s * local[:, 0] + c * local[:, 1],
                           centre[:, 2] + local[:, 2]]).astype(np.float32)  # fmt: skip
    pts = np.concatenate([pts, rng.uniform(-60, 60, (20000, 3)).astype(np.float32)])
    got = points_in_boxes(pts, boxes)
    assert got.sum() > 10000
    assert np.array_equal(got, _brute_force_counts(pts.astype(np.float64), boxes))
