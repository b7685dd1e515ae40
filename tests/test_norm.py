"""Resolution-aware batch norm on a foreign CNN and on our detectors, the detector-level
resolution switch, the trainer's per-slot hook and resolution slots in checkpoints."""

from __future__ import annotations

import copy

import pytest
import torch
from _shared import TINY_MODEL as TINY  # noqa: F401
from torch import nn

from mural.data.dataset import random_frames
from mural.models.checkpoint import (
    CheckpointError,
    ResolutionMeta,
    build_from_checkpoint,
    check_slots,
    load_meta,
    save_checkpoint,
)
from mural.models.config import ModelConfig
from mural.models.detector import Detector
from mural.models.multires import (
    ResolutionError,
    make_multires,
    resolutions_of,
    run_at,
    set_resolution,
)
from mural.models.norm import (
    BATCH_NORMS,
    ResolutionAwareBatchNorm,
    active_slot,
    make_resolution_aware,
    plain_batch_norms,
    resolution_norms,
)
from mural.models.norm import set_resolution as set_slot
from mural.train.config import RunConfig
from mural.train.trainer import train
from mural.types import Resolution

# ----------------------------------------------------------------------------- a foreign CNN


class Block(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c, c, 3, padding=1, bias=False)
        self.norm = nn.BatchNorm2d(c, eps=1e-3, momentum=0.3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.norm(self.conv(x)) + x)


class SmallNet(nn.Module):
    """Not ours: BatchNorm2d in a Sequential and a nested block, BatchNorm1d in a ModuleDict
    and as a plain attribute, one without affine parameters."""

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 6, 3, padding=1, bias=False), nn.BatchNorm2d(6),
                                  nn.ReLU())  # fmt: skip
        self.blocks = nn.ModuleList([Block(6), Block(6)])
        self.fc = nn.Linear(6, 5)
        self.heads = nn.ModuleDict({"a": nn.BatchNorm1d(5, affine=False), "b": nn.Identity()})
        self.out_norm = nn.BatchNorm1d(5, momentum=0.5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.stem(x)
        for b in self.blocks:
            x = b(x)
        y = self.fc(x.mean(dim=(2, 3)))
        return self.out_norm(self.heads["b"](self.heads["a"](y)))


def _pretrained() -> SmallNet:
    """A net whose BN statistics are no longer the defaults (so copying them is visible)."""
    torch.manual_seed(0)
    net = SmallNet().train()
    with torch.no_grad():
        for _ in range(3):
            net(torch.randn(8, 3, 6, 6) * 2 + 1)
        for m in net.modules():
            if isinstance(m, BATCH_NORMS) and m.affine:
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.5, 0.5)
    return net


def _bn_count(module: nn.Module) -> int:
    return sum(isinstance(m, BATCH_NORMS) for m in module.modules())


def test_conversion_keeps_outputs_at_every_slot() -> None:
    original = _pretrained().eval()
    converted = make_resolution_aware(copy.deepcopy(original), 3).eval()
    x = torch.randn(4, 3, 6, 6)
    want = original(x)
    for slot in range(3):
        set_slot(converted, slot)
        assert active_slot(converted) == slot
        assert torch.allclose(converted(x), want, atol=1e-6)


def test_every_batch_norm_is_replaced_with_its_kind_and_settings() -> None:
    original = _pretrained()
    before = [(n, m) for n, m in original.named_modules() if isinstance(m, BATCH_NORMS)]
    converted = make_resolution_aware(copy.deepcopy(original), [0.2, 0.3])
    norms = dict(resolution_norms(converted))
    assert plain_batch_norms(converted) == []
    assert sorted(norms) == sorted(n for n, _ in before) and len(before) == 5
    for name, bn in before:
        for slot in norms[name].slots:
            assert type(slot) is type(bn)
            assert (slot.eps, slot.momentum, slot.affine) == (bn.eps, bn.momentum, bn.affine)
            assert torch.equal(slot.running_mean, bn.running_mean)
            assert torch.equal(slot.running_var, bn.running_var)
            if bn.affine:
                assert torch.equal(slot.weight, bn.weight) and slot.weight is not bn.weight


def test_slots_accumulate_their_own_running_stats() -> None:
    net = make_resolution_aware(_pretrained(), 2).train()
    reference = copy.deepcopy(net)  # runs batch a only, on slot 0
    a, b = torch.randn(8, 3, 6, 6), torch.randn(8, 3, 6, 6) * 3 + 2
    set_slot(net, 0)
    net(a)
    set_slot(net, 1)
    net(b)
    set_slot(reference, 0)
    reference(a)
    for (name, norm), (_, ref) in zip(resolution_norms(net), resolution_norms(reference),
                                      strict=True):  # fmt: skip
        s0, s1, r0 = norm.slots[0], norm.slots[1], ref.slots[0]
        assert torch.allclose(s0.running_mean, r0.running_mean), name
        assert torch.allclose(s0.running_var, r0.running_var), name
        assert not torch.allclose(s1.running_mean, s0.running_mean), name
        assert int(s0.num_batches_tracked) == int(s1.num_batches_tracked)


def test_gradients_reach_only_the_active_slot() -> None:
    net = make_resolution_aware(_pretrained(), 3).train()
    set_slot(net, 1)
    net(torch.randn(8, 3, 6, 6)).square().sum().backward()
    affine = [(n, m) for n, m in resolution_norms(net) if m.slots[0].affine]
    assert affine
    for name, norm in affine:
        assert norm.slots[1].weight.grad is not None and norm.slots[1].weight.grad.abs().sum() > 0
        for i in (0, 2):
            assert norm.slots[i].weight.grad is None and norm.slots[i].bias.grad is None, name
    assert net.stem[0].weight.grad is not None  # shared weights still learn


def test_state_dict_keys_are_deterministic_and_reconversion_is_clear() -> None:
    a = make_resolution_aware(SmallNet(), 2)
    b = make_resolution_aware(SmallNet(), 2)
    assert list(a.state_dict()) == list(b.state_dict())
    assert "stem.1.slots.1.running_var" in a.state_dict()
    assert "blocks.0.norm.slots.0.weight" in a.state_dict()
    assert "heads.a.slots.1.running_mean" in a.state_dict()
    keys = list(a.state_dict())
    assert make_resolution_aware(a, 2) is a and list(a.state_dict()) == keys  # idempotent
    with pytest.raises(ValueError, match="already resolution-aware with 2 slots.*to 3"):
        make_resolution_aware(a, 3)
    with pytest.raises(IndexError, match="slot 2 out of range: this norm holds 2 slots"):
        set_slot(a, 2)
    with pytest.raises(ValueError, match="positive int"):
        make_resolution_aware(SmallNet(), 0)
    bn = nn.BatchNorm3d(4)
    wrapped = make_resolution_aware(bn, 2)
    assert isinstance(wrapped, ResolutionAwareBatchNorm) and type(wrapped.slots[1]) is nn.BatchNorm3d


# ----------------------------------------------------------------------------- our detectors


def _config(**update) -> ModelConfig:
    return ModelConfig.model_validate(TINY | update)


def _points(seed: int = 0, n: int = 400) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    scale, shift = torch.tensor([16, 16, 4, 1, 0]), torch.tensor([8, 8, 3, 0, 0])
    return [torch.rand(n, 5, generator=g) * scale - shift]


PILLARNET = TINY | {
    "arch": "pillarnet",
    "sparse": {"channels": [8, 8, 8, 8], "blocks_per_stage": 1},
    "bev": {"layer_nums": [1], "layer_strides": [1], "num_filters": [8],
            "upsample_factors": [2.0], "num_upsample_filters": [8]},
}


@pytest.mark.parametrize("raw", [TINY, PILLARNET], ids=["pointpillars", "pillarnet"])
def test_detector_conversion_replaces_every_batch_norm(raw) -> None:
    model = Detector(ModelConfig.model_validate(raw))
    count = _bn_count(model)
    assert count > 5
    make_multires(model)
    assert plain_batch_norms(model) == []
    assert len(resolution_norms(model)) == count
    assert all(m.num_slots == 2 for _, m in resolution_norms(model))
    if raw is PILLARNET:  # BatchNorm1d inside the sparse blocks
        assert any(".bn1" in n for n, _ in resolution_norms(model.sparse_backbone))


def test_detector_set_resolution_switches_grid_and_slot_and_keeps_outputs() -> None:
    torch.manual_seed(0)
    plain = Detector(_config()).eval()
    model = make_multires(copy.deepcopy(plain)).eval()
    assert [r.pillar_size for r in model.resolutions] == [0.25, 0.5]
    chosen = set_resolution(model, 0.5)
    assert chosen.grid.shape == (32, 32, 1) and model.grid == chosen.grid
    assert {m.index for _, m in resolution_norms(model)} == {1}
    plain.set_grid(chosen.grid)
    pts = _points()
    for ta, tb in zip(plain(pts).tasks, model(pts).tasks, strict=True):
        assert torch.allclose(ta.heatmap, tb.heatmap, atol=1e-5)
    assert model.head.decode(model(pts), model.grid, model.output_stride) is not None
    set_resolution(model, Resolution(_config().grid_for(0.25)))
    assert active_slot(model) == 0 and model.grid.shape == (64, 64, 1)
    with pytest.raises(ResolutionError, match=r"no resolution with pillar size 0.3 m; it holds \[0.250, 0.500\]"):
        set_resolution(model, 0.3)


def test_run_at_uses_the_slot_when_held_and_the_grid_alone_otherwise() -> None:
    model = make_multires(Detector(_config())).eval()
    run_at(model, 0.5)
    assert active_slot(model) == 1 and model.grid.shape == (32, 32, 1)
    run_at(model, 0.125)  # not held: a mismatched pillar size keeps the current slot
    assert active_slot(model) == 1 and model.grid.shape == (128, 128, 1)


def test_run_at_finds_a_slot_by_its_name_to_the_mm() -> None:
    third = Resolution(_config().grid_for(16 / 48))  # 0.3333 m, named 0.333
    model = make_multires(Detector(_config()), [Resolution(_config().grid_for(0.25)), third]).eval()
    run_at(model, 0.333)
    assert active_slot(model) == 1 and model.grid.shape == (48, 48, 1)


def test_a_shared_bn_detector_switches_only_the_grid() -> None:
    model = make_multires(Detector(_config()), resolution_aware_bn=False)
    assert plain_batch_norms(model) and not resolution_norms(model)
    set_resolution(model, 0.5)
    assert model.grid.shape == (32, 32, 1)
    # without a table, the config's trained sizes are the slots
    bare = Detector(_config())
    assert [r.pillar_size for r in resolutions_of(bare)] == [0.25, 0.5]
    with pytest.raises(ResolutionError, match="appears twice"):
        make_multires(Detector(_config()), [resolutions_of(bare)[0]] * 2)


# ----------------------------------------------------------------------------- training


def _run(**train_cfg) -> RunConfig:
    return RunConfig.model_validate(
        {"model": TINY, "train": {"epochs": 1, "batch_size": 2, "checkpoint_every": 100} | train_cfg}
    )


def test_training_two_resolutions_feeds_each_slot_its_own_resolution(tmp_path) -> None:
    seen: list[tuple[float, int]] = []  # (resolution being trained, slot that ran)
    current = {"size": None}

    def on_resolution(model, index, size):
        current["size"] = size
        assert active_slot(model) == index  # the trainer switched before calling us
        if not seen:  # first call: hooks on one layer's slots, to see which one runs
            norm = dict(resolution_norms(model))["head.shared.1"]
            for i, slot in enumerate(norm.slots):
                slot.register_forward_hook(lambda m, a, o, i=i: seen.append((current["size"], i)))

    torch.manual_seed(0)
    result = train(_run(), tmp_path / "aware", frames_train=random_frames(4, seed=1),
                   progress=False, on_resolution=on_resolution)  # fmt: skip
    assert seen and all((size, slot) in {(0.25, 0), (0.5, 1)} for size, slot in seen)
    assert {slot for _, slot in seen} == {0, 1}
    init = Detector(_config())
    norm = dict(resolution_norms(result.model))["bev.blocks.0.1"]
    s0, s1 = norm.slots
    assert not torch.allclose(s0.running_mean, s1.running_mean)
    assert not torch.allclose(s0.running_mean, init.bev.blocks[0][1].running_mean)
    assert int(s0.num_batches_tracked) == int(s1.num_batches_tracked) == 2
    meta = load_meta(result.checkpoint)
    assert meta.resolution_aware_bn and meta.extra["shared_bn"] is False
    rebuilt = build_from_checkpoint(result.checkpoint)
    assert len(resolution_norms(rebuilt)) == len(resolution_norms(result.model))
    own = result.model.state_dict()
    assert all(torch.equal(v, own[k]) for k, v in rebuilt.state_dict().items())
    # the shared-BN ablation keeps plain BatchNorm
    shared = train(_run(), tmp_path / "shared", frames_train=random_frames(4, seed=1),
                   progress=False, shared_bn=True)  # fmt: skip
    assert not resolution_norms(shared.model) and plain_batch_norms(shared.model)
    assert load_meta(shared.checkpoint).resolution_aware_bn is False
    assert not resolution_norms(build_from_checkpoint(shared.checkpoint))


# ----------------------------------------------------------------------------- checkpoints


def test_checkpoint_slots_round_trip_and_mismatches_are_clear(tmp_path) -> None:
    cfg = _config()
    table = [*resolutions_of(Detector(cfg)), Resolution(cfg.grid_for(16 / 48), synthesized=True)]
    model = make_multires(Detector(cfg), table)
    meta = save_checkpoint(tmp_path / "m", model)
    assert meta.resolution_aware_bn
    assert meta.resolutions == [
        ResolutionMeta(0.25, [64, 64, 1]), ResolutionMeta(0.5, [32, 32, 1]),
        ResolutionMeta(16 / 48, [48, 48, 1], True),
    ]  # fmt: skip
    rebuilt = build_from_checkpoint(tmp_path / "m")
    assert [(r.pillar_size, r.synthesized) for r in rebuilt.resolutions] == [
        (0.25, False), (0.5, False), (16 / 48, True)
    ]
    check_slots(meta, rebuilt)
    with pytest.raises(CheckpointError, match=r"holds resolution slots \['0.25', '0.5', '0.333333\*'\], the model \['0.25', '0.5'\]"):
        check_slots(meta, make_multires(Detector(cfg)), "ckpt")
    with pytest.raises(CheckpointError, match="resolution-aware BatchNorm, the model shared"):
        check_slots(meta, make_multires(Detector(cfg), table, resolution_aware_bn=False), "ckpt")
    with pytest.raises(CheckpointError, match="hold 3 resolution slots, but 2 resolutions"):
        save_checkpoint(tmp_path / "bad", model, resolutions=meta.resolutions[:2])
