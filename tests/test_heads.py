"""CenterHead: targets, losses, decoding round trips at two resolutions, and the peak-patch
attribute computation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from mural.models.heads import (
    CenterHead,
    CenterHeadConfig,
    HeadOutput,
    HeadTargets,
    TaskOutput,
    focal_loss,
    gaussian_radius,
)
from mural.types import GridSpec

RANGE = (-16.0, -16.0, -3.0, 16.0, 16.0, 1.0)
IN_CH = 6


def make_head(**kw) -> CenterHead:
    torch.manual_seed(0)
    return CenterHead(CenterHeadConfig(in_channels=IN_CH, shared_channels=8, head_channels=8, **kw))


def grid(nx: int) -> GridSpec:
    return GridSpec.from_grid(RANGE, nx)


def gt_scene(head: CenterHead) -> tuple[np.ndarray, np.ndarray]:
    """Boxes of several classes, far enough apart for NMS, with negative and positive yaws."""
    rows = [
        ("car", [2.3, -4.1, -1.0, 4.5, 1.9, 1.6, 0.4, 3.0, -1.0]),
        ("car", [-9.7, 8.2, -0.8, 4.1, 1.8, 1.5, -2.9, 0.0, 0.5]),
        ("truck", [10.1, 9.4, -0.5, 8.0, 2.6, 3.1, -1.2, -2.0, 0.0]),
        ("pedestrian", [-3.35, -11.6, -1.1, 0.7, 0.6, 1.8, 1.9, 0.8, 0.8]),
        ("traffic_cone", [6.6, -12.2, -1.5, 0.4, 0.4, 0.9, 0.0, 0.0, 0.0]),
        ("bus", [-11.0, -3.0, 0.0, 11.0, 2.9, 3.4, 3.1, 1.0, 2.0]),
    ]
    boxes = np.array([r for _, r in rows], np.float32)
    return boxes, head.labels_from_names([n for n, _ in rows])


def outputs_from_targets(head: CenterHead, targets: HeadTargets, b: int = 0) -> HeadOutput:
    """Logits that reproduce the target heatmap and attribute maps equal to the targets at
    every centre cell: what a perfect network would output."""
    tasks = []
    for t in targets.tasks:
        logits = torch.logit(t.heatmap.clamp(1e-6, 1 - 1e-6))
        bsz, _, h, w = t.heatmap.shape
        reg = torch.zeros(bsz, t.regression.shape[-1], h * w)
        for i in range(bsz):
            m = t.mask[i]
            reg[i, :, t.indices[i, m]] = torch.nan_to_num(t.regression[i, m]).T
        tasks.append(TaskOutput(logits, reg.reshape(bsz, -1, h, w)))
    h, w = tasks[0].heatmap.shape[-2:]
    return HeadOutput(torch.zeros(tasks[0].heatmap.shape[0], 8, h, w), tasks)


def test_gaussian_radius_grows_with_size():
    r = gaussian_radius(torch.tensor([2.0, 8.0, 20.0]), torch.tensor([2.0, 4.0, 10.0]), 0.1)
    assert torch.all(r[1:] > r[:-1]) and torch.all(r > 0)


def test_targets_at_known_box():
    head = make_head()
    g = grid(64)  # 0.5 m cells, stride 2: 1 m feature cells, 32 x 32 map
    box = np.array([[2.3, -4.1, -1.0, 4.5, 1.9, 1.6, 0.4, 3.0, -1.0]], np.float32)
    tg = head.targets([box], [head.labels_from_names(["car"])], g, stride=2)
    car = tg.tasks[0]
    ix, iy = 18, 11  # (2.3 + 16) / 1 = 18.3, (-4.1 + 16) / 1 = 11.9
    assert car.heatmap.shape == (1, 1, 32, 32)
    assert car.heatmap[0, 0, iy, ix] == 1.0
    assert int((car.heatmap == 1).sum()) == 1
    for dy, dx in [(2, 0), (-2, 0), (0, 2), (0, -2)]:  # radius at least 2 cells
        assert car.heatmap[0, 0, iy + dy, ix + dx] > 0
    assert int(car.mask.sum()) == 1 and car.indices[0, 0] == iy * 32 + ix
    expected = [0.3, 0.9, -1.0, *np.log([4.5, 1.9, 1.6]), math.sin(0.4), math.cos(0.4), 3.0, -1.0]
    assert torch.allclose(
        car.regression[0, 0], torch.tensor(expected, dtype=torch.float32), atol=1e-5
    )
    assert all(float(t.heatmap.sum()) == 0 and not t.mask.any() for t in tg.tasks[1:])


def naive_heatmap(centres: list[tuple[int, int]], radii: list[int], h: int, w: int) -> np.ndarray:
    """CenterNet's draw_umich_gaussian, one box at a time with Python loops."""
    out = np.zeros((h, w))
    for (cx, cy), r in zip(centres, radii, strict=True):
        sigma = (2 * r + 1) / 6
        for y in range(cy - r, cy + r + 1):
            for x in range(cx - r, cx + r + 1):
                if 0 <= y < h and 0 <= x < w:
                    v = math.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma**2))
                    out[y, x] = max(out[y, x], v)
    return out


def test_heatmap_matches_centernet_gaussians():
    head = make_head()
    g = grid(64)
    # Two overlapping cars of different sizes and one at the map's corner.
    boxes = np.array(
        [
            [0.5, 0.5, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0],
            [3.5, 1.5, 0.0, 9.0, 6.0, 1.5, 0.0, 0.0, 0.0],
            [-15.5, 15.5, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0],
        ],
        np.float32,
    )
    tg = head.targets([boxes], [np.zeros(3, np.int64)], g, 2).tasks[0].heatmap[0, 0]
    sizes = torch.tensor(boxes[:, 3]), torch.tensor(boxes[:, 4])
    radii = [max(2, int(r)) for r in gaussian_radius(*sizes, 0.1).tolist()]
    assert radii[1] > radii[0] >= 2
    expected = naive_heatmap([(16, 16), (19, 17), (0, 31)], radii, 32, 32)
    np.testing.assert_allclose(tg.numpy(), expected, atol=1e-6)


def test_targets_skip_outside_and_ignored_boxes():
    head = make_head()
    boxes = np.array(
        [
            [30.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0],
        ],
        np.float32,
    )
    tg = head.targets([boxes], [np.array([0, -1])], grid(64), stride=2)
    assert all(not t.mask.any() and float(t.heatmap.max()) == 0 for t in tg.tasks)


def test_targets_cap_objects_per_task():
    head = make_head(max_objects=3)
    xs = np.linspace(-14, 14, 8)
    boxes = np.array([[x, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0] for x in xs], np.float32)
    tg = head.targets([boxes], [np.zeros(8, np.int64)], grid(64), stride=2)
    assert tg.tasks[0].mask.shape == (1, 3) and int(tg.tasks[0].mask.sum()) == 3


def test_targets_reject_bad_input():
    head = make_head()
    with pytest.raises(ValueError, match=r"\(M, 9\)"):
        head.targets([np.zeros((2, 7), np.float32)], [np.zeros(2)], grid(64), 2)
    with pytest.raises(ValueError, match="label 99"):
        head.targets([np.zeros((1, 9), np.float32)], [np.array([99])], grid(64), 2)
    with pytest.raises(ValueError, match="stride"):
        head.targets([np.zeros((0, 9), np.float32)], [np.zeros(0)], grid(64), 3)


@pytest.mark.parametrize("nx,stride", [(64, 2), (160, 4)])
def test_decode_recovers_ground_truth(nx: int, stride: int):
    head = make_head()
    boxes, labels = gt_scene(head)
    g = grid(nx)
    tg = head.targets([boxes, boxes[:2]], [labels, labels[:2]], g, stride)
    dets = head.decode(outputs_from_targets(head, tg), g, stride)
    assert len(dets) == 2 and len(dets[1]) == 2
    d = dets[0]
    assert d.class_names == head.class_names and len(d) == len(boxes)
    assert d.boxes.dtype == np.float32 and d.boxes.shape == (len(boxes), 9)
    for box, label in zip(boxes, labels, strict=True):
        j = int(np.argmin(np.linalg.norm(d.boxes[:, :2] - box[:2], axis=1)))
        assert d.labels[j] == label
        np.testing.assert_allclose(d.boxes[j], box, atol=1e-4)
        assert d.scores[j] > 0.99


def test_decode_threshold_nms_and_range():
    head = make_head()
    g = grid(64)
    boxes, labels = gt_scene(head)
    out = outputs_from_targets(head, head.targets([boxes], [labels], g, 2))
    # A second, weaker car peak with the same box 1 m further along x: circle NMS (2 m for
    # cars) and rotated NMS (IoU > 0.2) both remove it.
    out.tasks[0].heatmap[0, 0, 11, 20] = 3.0
    out.tasks[0].heatmap[0, 0, 11, 19] = -10.0
    out.tasks[0].regression[0, :, 11, 20] = out.tasks[0].regression[0, :, 11, 18]
    out.tasks[0].regression[0, 0, 11, 20] -= 1.0
    n_first = len(head.decode(out, g, 2)[0])
    assert n_first == len(boxes)
    no_nms = make_head(nms="none")
    assert len(no_nms.decode(out, g, 2)[0]) == len(boxes) + 1
    assert len(make_head(score_threshold=0.9999999).decode(out, g, 2)[0]) == 0
    assert len(make_head(nms="rotated").decode(out, g, 2)[0]) == len(boxes)
    # Push the pedestrian's z (cell x 12, y 4) out of the range filter.
    out.tasks[5].regression[0, 2, 4, 12] = 50.0
    assert len(head.decode(out, g, 2)[0]) == len(boxes) - 1


def test_decode_checks_map_size():
    head = make_head()
    head.eval()
    out = head(torch.zeros(1, IN_CH, 32, 32))
    with pytest.raises(ValueError, match="grid and stride"):
        head.decode(out, grid(64), 4)


def test_focal_loss_prefers_correct_heatmap_and_handles_no_objects():
    head = make_head()
    boxes, labels = gt_scene(head)
    tg = head.targets([boxes], [labels], grid(64), 2).tasks[0].heatmap
    good = torch.logit(tg.clamp(0.01, 0.99))
    wrong = torch.roll(good, shifts=(7, 9), dims=(2, 3))
    assert focal_loss(good, tg) < focal_loss(wrong, tg)
    empty = torch.zeros_like(tg)
    value = focal_loss(torch.randn_like(tg), empty)
    assert torch.isfinite(value) and value > 0


def test_head_loss_terms():
    head = make_head()
    g = grid(64)
    boxes, labels = gt_scene(head)
    boxes[0, 7:9] = np.nan  # unknown velocity: left out of the loss
    tg = head.targets([boxes], [labels], g, 2)
    perfect = outputs_from_targets(head, tg)
    losses = head.loss(perfect, tg)
    assert losses.regression.item() == pytest.approx(0.0, abs=1e-6)
    shifted = outputs_from_targets(head, tg)
    shifted.tasks[0].regression[:, 2] += 1.0  # 1 m of z error on the car task
    loss_z = head.loss(shifted, tg).regression.item()
    assert loss_z == pytest.approx(0.25 * 1.0, rel=1e-3)  # code weight 1, reg weight 0.25
    empty = head.targets([np.zeros((0, 9), np.float32)], [np.zeros(0)], g, 2)
    model_out = head(torch.randn(1, IN_CH, 32, 32))
    none = head.loss(model_out, empty)
    assert torch.isfinite(none.total) and none.regression.item() == 0.0
    assert set(none.as_floats()) == {"heatmap", "regression", "total"}


def randomise_bn(module: nn.Module) -> None:
    g = torch.Generator().manual_seed(1)
    for m in module.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.3)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.randn(m.num_features, generator=g))
            m.bias.data.copy_(torch.randn(m.num_features, generator=g))


@pytest.mark.parametrize("leak", [0.0, 0.1])
def test_attributes_at_peaks_equal_full_map(leak: float):
    head = make_head(attribute_leak=leak)
    randomise_bn(head)
    head.eval()
    feats = torch.randn(2, IN_CH, 12, 17)
    shared = head.forward_shared(feats)
    full = head.forward_attributes(shared)
    peaks = torch.tensor(
        [[0, 0, 0], [1, 11, 16], [0, 11, 0], [1, 0, 16], [0, 5, 8], [1, 1, 15], [0, 6, 1]]
    )
    assert head.patch_radius == 2
    for task in range(len(head.config.tasks)):
        sparse = head.attributes_at(shared, task, peaks)
        dense = full[task][peaks[:, 0], :, peaks[:, 1], peaks[:, 2]]
        assert sparse.shape == (len(peaks), 10)
        assert torch.allclose(sparse, dense, atol=1e-5), (task, (sparse - dense).abs().max())
    assert head.attributes_at(shared, 0, torch.zeros(0, 3, dtype=torch.long)).shape == (0, 10)


def test_predict_sparse_attributes_matches_dense():
    head = make_head(score_threshold=0.0, topk=40)
    randomise_bn(head)
    head.eval()
    g = GridSpec.from_grid(RANGE, 48)
    feats = torch.randn(2, IN_CH, 24, 24)
    dense = head.predict(feats, g, 2)
    sparse = head.predict(feats, g, 2, sparse_attributes=True)
    for a, b in zip(dense, sparse, strict=True):
        assert len(a) > 0 and len(a) == len(b)
        # float32 noise: the patch path sums the convs in another order, and random weights
        # make sizes of a few hundred metres, whose last bits differ by ~1e-6 relative
        np.testing.assert_allclose(a.boxes, b.boxes, rtol=1e-5, atol=1e-4)
        np.testing.assert_array_equal(a.labels, b.labels)


def test_fused_branches_with_resolution_aware_bn_equal_the_full_map():
    """The patch path runs a task's branches as one (stacked first convs, block-diagonal
    later ones, BN as scale and shift) with the active BN slot, and only in eval mode."""
    from mural.models.heads import _fusable
    from mural.models.norm import make_resolution_aware, set_resolution

    head = make_head()
    randomise_bn(head)
    make_resolution_aware(head, 3)
    for i, (_, m) in enumerate(sorted(head.named_modules())):
        if isinstance(m, nn.BatchNorm2d):
            with torch.no_grad():
                m.running_mean.add_(0.1 * i)  # slots differ
    set_resolution(head, 2)
    head.eval()
    branches = list(head.attribute_heads[0].values())
    assert _fusable(branches)
    shared = head.forward_shared(torch.randn(1, IN_CH, 10, 13))
    full = head.forward_attributes(shared)
    peaks = torch.tensor([[0, 0, 0], [0, 9, 12], [0, 4, 6], [0, 9, 0]])
    for task in range(len(head.config.tasks)):
        got = head.attributes_at(shared, task, peaks)
        want = full[task][peaks[:, 0], :, peaks[:, 1], peaks[:, 2]]
        # outputs of tens: 1e-4 is float32 noise of sums of that size
        assert torch.allclose(got, want, rtol=1e-5, atol=1e-4), (got - want).abs().max()
    head.train()
    assert not _fusable(branches)


def test_train_step_at_two_grid_sizes_with_same_weights():
    head = make_head()
    head.train()
    boxes, labels = gt_scene(head)
    for nx, stride in [(64, 2), (96, 2)]:
        g = grid(nx)
        side = nx // stride
        feats = torch.randn(2, IN_CH, side, side)
        out = head(feats)
        assert out.tasks[1].heatmap.shape == (2, 2, side, side)
        assert out.tasks[1].regression.shape == (2, 10, side, side)
        losses = head.loss(out, head.targets([boxes, boxes[:3]], [labels, labels[:3]], g, stride))
        head.zero_grad()
        losses.total.backward()
        assert torch.isfinite(losses.total)
        for name, p in head.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert head.heatmap_heads[0][0].weight.grad.abs().sum() > 0
        assert head.attribute_heads[0]["size"][0].weight.grad.abs().sum() > 0


def test_structure_and_config_checks():
    head = make_head()
    n_bn = sum(isinstance(m, nn.BatchNorm2d) for m in head.modules())
    assert n_bn == 1 + len(head.config.tasks) * 6  # shared + heatmap + 5 attribute branches
    assert head.heatmap_heads[2][-1].bias.detach().tolist() == pytest.approx([-2.19, -2.19])
    assert head.class_names[:3] == ("car", "truck", "construction_vehicle")
    assert head.labels_from_names(["bus", "unicycle"]).tolist() == [3, -1]
    with pytest.raises(ValueError, match="twice"):
        CenterHeadConfig(in_channels=4, tasks=(("car",), ("car", "bus")))
    with pytest.raises(ValueError, match="nms"):
        CenterHeadConfig(in_channels=4, nms="soft")
    with pytest.raises(ValueError, match="code_weights"):
        CenterHeadConfig(in_channels=4, code_weights=(1.0, 1.0))
    with pytest.raises(ValueError, match="circle_nms_dist"):
        CenterHeadConfig(in_channels=4, tasks=(("unicycle",),))
    no_vel = CenterHead(CenterHeadConfig(in_channels=4, with_velocity=False, tasks=(("car",),)))
    assert no_vel(torch.zeros(1, 4, 8, 8)).tasks[0].regression.shape[1] == 8
    with pytest.raises(ValueError, match="features"):
        head(torch.zeros(1, IN_CH + 1, 8, 8))


def test_a_leaky_attribute_branch_still_learns_where_a_relu_one_is_silent():
    """With every hidden unit off a ReLU branch gives its output bias and no gradient to its
    weights; with a leak the same branch passes one back (the heatmap branches keep ReLU)."""
    grads = {}
    for leak in (0.0, 0.01):
        head = make_head(attribute_leak=leak)
        vel = head.attribute_heads[0]["vel"]
        assert isinstance(vel[2], nn.LeakyReLU if leak else nn.ReLU)
        assert isinstance(head.heatmap_heads[0][2], nn.ReLU)
        nn.init.constant_(vel[1].bias, -100.0)  # every hidden unit off
        out = vel(torch.randn(1, 8, 5, 5))
        if not leak:
            assert torch.equal(out, vel[-1].bias.detach()[None, :, None, None].expand_as(out))
        out.sum().backward()
        grads[leak] = vel[0].weight.grad.abs().sum().item()
    assert grads[0.0] == 0.0 and grads[0.01] > 0.0
    with pytest.raises(ValueError, match="attribute_leak"):
        CenterHeadConfig(in_channels=4, attribute_leak=1.0)
