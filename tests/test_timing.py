"""Stage and per-layer timing of a detector."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mural.anytime.timing import apply_resolution, run_timed, time_stages
from mural.models.config import ModelConfig
from mural.models.detector import Detector
from mural.ops.sparse import recording, sparse_convs
from mural.types import Detections, PointCloud, Resolution


def tiny_model() -> Detector:
    torch.manual_seed(0)
    cfg = ModelConfig(
        name="tiny_pillarnet",
        arch="pillarnet",
        point_range=(-16.0, -16.0, -3.0, 16.0, 16.0, 3.0),
        pillar_sizes=[0.25, 0.4, 0.5],
        pfe={"channels": [8]},
        sparse={"channels": [8, 16, 16, 16]},
        bev={"layer_nums": [1], "layer_strides": [1], "num_filters": [16],
             "upsample_factors": [2.0], "num_upsample_filters": [16]},
        head={"shared_channels": 8, "head_channels": 8},
    )
    return Detector(cfg).eval()


def cloud(n: int = 3000, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-16, -16, -2, 0, 0], [16, 16, 2, 255, 0], (n, 5)).astype(np.float32)
    return PointCloud.from_array(pts)


@pytest.fixture(scope="module")
def model() -> Detector:
    return tiny_model()


def test_stage_times_are_positive_and_match_the_plain_run(model: Detector) -> None:
    c = cloud()
    dets, times = time_stages(model, c)
    assert isinstance(dets, Detections)
    assert all(getattr(times, s) > 0 for s in ("pfe", "sparse", "dense", "post"))
    with torch.no_grad():
        plain = model.predict([torch.from_numpy(c.points)])[0]
    np.testing.assert_array_equal(dets.boxes, plain.boxes)
    np.testing.assert_array_equal(dets.scores, plain.scores)


def test_per_layer_timing_names_counts_and_cleanup(model: Detector) -> None:
    c = cloud(5000, 1)
    convs = sparse_convs(model.sparse_backbone)
    with recording(model.sparse_backbone) as rec:
        run = run_timed(model, c, per_layer=True)
    assert [t.name for t in run.layers] == [n for n, _ in convs]
    assert [(t.num_in, t.num_out) for t in run.layers] == [rec[n][-1] for n, _ in convs]
    assert all(t.seconds > 0 for t in run.layers)
    # The convs run inside the sparse stage, so their times add up to no more than it.
    assert sum(t.seconds for t in run.layers) <= run.times.sparse
    assert all(not m._forward_hooks and not m._forward_pre_hooks for _, m in convs)


def test_no_hooks_and_no_layers_when_per_layer_is_off(model: Detector) -> None:
    seen: list[int] = []
    convs = sparse_convs(model.sparse_backbone)
    orig = [m.forward for _, m in convs]
    try:
        for _, m in convs:
            fwd = m.forward

            def spy(x, _fwd=fwd, _m=m):  # type: ignore[no-untyped-def]
                seen.append(len(_m._forward_hooks) + len(_m._forward_pre_hooks))
                return _fwd(x)

            m.forward = spy  # type: ignore[method-assign]
        run = run_timed(model, cloud())
    finally:
        for (_, m), f in zip(convs, orig, strict=True):
            m.forward = f  # type: ignore[method-assign]
    assert run.layers == () and run.bev is None
    assert seen and set(seen) == {0}


def test_apply_resolution_switches_the_grid_and_the_output(model: Detector) -> None:
    c = cloud()
    shapes = []
    for size in (0.25, 0.5):
        apply_resolution(model, Resolution(model.config.grid_for(size)))
        assert model.grid.cell_size[0] == size
        shapes.append(run_timed(model, c).bev_shape)
    assert shapes[0][-1] == 2 * shapes[1][-1]


def test_non_cloud_input_is_refused(model: Detector) -> None:
    with pytest.raises(TypeError, match="PointCloud"):
        run_timed(model, np.zeros((10, 5), np.float32))  # type: ignore[arg-type]
