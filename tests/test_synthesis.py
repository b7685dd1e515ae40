"""Batch-norm synthesis: the quadratic fit per channel, the variance floor, the refusals, the
synthesized checkpoint running at a new resolution, the BN-parameter figure and the CLI."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch
from _shared import one_thread  # noqa: F401

from mural.anytime.synthesis import (
    BN_PARAMS,
    SynthesisError,
    bn_parameter_means,
    fit_quadratic,
    parse_grids,
    synthesize,
    synthesize_command,
)
from mural.anytime.synthesis_plot import pick_layers, plot_bn_parameters
from mural.data.dataset import random_frames
from mural.models.checkpoint import (
    CheckpointError,
    build_from_checkpoint,
    check_compatible,
    checkpoint_paths,
    load_checkpoint,
    load_meta,
    save_checkpoint,
)
from mural.models.config import ModelConfig
from mural.models.detector import Detector
from mural.models.multires import make_multires, set_resolution
from mural.models.norm import active_slot, resolution_norms
from mural.train.config import RunConfig
from mural.train.trainer import train

TINY = {
    "name": "tiny",
    "arch": "pointpillars",
    "class_names": ["car", "pedestrian"],
    "point_range": [-8, -8, -3, 8, 8, 3],
    "pillar_sizes": [0.2, 0.25, 0.5],  # grids 80, 64, 32; the network stride is 8
    "pfe": {"channels": [8]},
    "bev": {"layer_nums": [1, 1, 1], "num_filters": [8, 8, 8], "num_upsample_filters": [8, 8, 8]},
    "head": {"tasks": [["car"], ["pedestrian"]], "shared_channels": 8, "head_channels": 8},
}
CENTERPOINT = TINY | {
    "arch": "centerpoint",
    "voxel_height": 0.2,  # 30 voxels along z
    "sparse": {"channels": [8, 8, 8, 8], "blocks_per_stage": 1},
    "bev": {"layer_nums": [1], "layer_strides": [1], "num_filters": [8],
            "upsample_factors": [2.0], "num_upsample_filters": [8]},
}  # fmt: skip
AREA_SCALE = 6400.0  # 80 x 80, the finest trained grid
NEW_GRIDS = [48, 16, 96]  # between trained ones, beyond the coarsest, beyond the finest



def _coeffs(channels: int, param: str, g: torch.Generator) -> torch.Tensor:
    """(3, C) coefficients c0 + c1 a + c2 a^2 in a = area / 6400; variances stay positive."""
    c = torch.rand(3, channels, generator=g, dtype=torch.float64)
    if param == "running_var":
        return c * torch.tensor([[1.0], [0.5], [0.5]], dtype=torch.float64) + torch.tensor(
            [[1.0], [0.0], [0.0]], dtype=torch.float64
        )
    return c * 2 - 1


def _quad(c: torch.Tensor, area: float) -> torch.Tensor:
    a = area / AREA_SCALE
    return c[0] + c[1] * a + c[2] * a * a


def _quadratic_checkpoint(path, raw=TINY, dip_layer: str | None = None):
    """A resolution-aware checkpoint whose BN tensors are exact quadratics of grid area.

    ``dip_layer``'s variance is 0.05 + 2 (a - 0.64)(a - 0.16): 0.05 at grids 64 and 32,
    positive at 80, below zero at grid 48 (a = 0.36).
    """
    torch.manual_seed(0)
    cfg = ModelConfig.model_validate(raw)
    model = make_multires(Detector(cfg))
    g = torch.Generator().manual_seed(1)
    coeffs: dict[tuple[str, str], torch.Tensor] = {}
    areas = [r.grid.num_bev_cells for r in model.resolutions]
    with torch.no_grad():
        for name, norm in resolution_norms(model):
            for param in BN_PARAMS:
                c = _coeffs(norm.slots[0].num_features, param, g)
                if param == "running_var" and name == dip_layer:
                    c = torch.zeros_like(c) + torch.tensor([[0.05 + 2 * 0.64 * 0.16], [-1.6], [2.0]],
                                                           dtype=torch.float64)  # fmt: skip
                coeffs[name, param] = c
                for slot, area in zip(norm.slots, areas, strict=True):
                    getattr(slot, param).copy_(_quad(c, area))
    save_checkpoint(path, model)
    return coeffs


def _slot(state, layer: str, slot: int, param: str) -> torch.Tensor:
    return state[f"{layer}.slots.{slot}.{param}"]


# ----------------------------------------------------------------------------- the fit


def test_fit_recovers_a_quadratic_per_column_with_large_areas() -> None:
    areas = np.array([1024.0**2, 768.0**2, 512.0**2, 384.0**2])
    rng = np.random.default_rng(0)
    c = rng.normal(size=(3, 5))
    a = areas / 1e6
    values = c[0] + np.outer(a, c[1]) + np.outer(a**2, c[2])
    new = np.array([640.0**2, 256.0**2])
    want = c[0] + np.outer(new / 1e6, c[1]) + np.outer((new / 1e6) ** 2, c[2])
    assert np.allclose(fit_quadratic(areas, values, new), want, atol=1e-9)


def test_synthesized_values_equal_the_quadratic_at_the_new_grids(tmp_path) -> None:
    coeffs = _quadratic_checkpoint(tmp_path / "m")
    report = synthesize(tmp_path / "m", NEW_GRIDS, tmp_path / "s")
    assert [r.grid[:2] for r in report.added] == [[48, 48], [16, 16], [96, 96]]
    assert [r.pillar_size for r in report.added] == pytest.approx([16 / 48, 1.0, 16 / 96])
    assert report.clamped == 0 and report.num_layers == len({k[0] for k in coeffs})
    _, state, meta = load_checkpoint(tmp_path / "s")
    assert meta.resolution_aware_bn
    assert [(r.grid[0], r.synthesized) for r in meta.resolutions] == [
        (80, False), (64, False), (32, False), (48, True), (16, True), (96, True)
    ]
    for (layer, param), c in coeffs.items():
        for k, grid in enumerate(NEW_GRIDS):
            got = _slot(state, layer, 3 + k, param).double()
            assert torch.allclose(got, _quad(c, grid * grid), atol=1e-5), (layer, param, grid)
        assert int(_slot(state, layer, 3, "num_batches_tracked")) == 0
    # the trained slots and every other weight are untouched
    _, before, _ = load_checkpoint(tmp_path / "m")
    assert all(torch.equal(before[k], state[k]) for k in before)


def test_negative_variances_are_raised_to_the_floor_and_counted(tmp_path, capsys) -> None:
    layer = "head.shared.1"
    _quadratic_checkpoint(tmp_path / "m", dip_layer=layer)
    report = synthesize_command(tmp_path / "m", "48,16", tmp_path / "s", False)
    channels = TINY["head"]["shared_channels"]
    assert report.clamped == channels and report.clamped_by_layer == {layer: channels}
    assert report.num_variances > channels
    _, state, _ = load_checkpoint(tmp_path / "s")
    # the floor is a tenth of the smallest trained variance, 0.05
    assert torch.allclose(_slot(state, layer, 3, "running_var"), torch.full((channels,), 0.005))
    assert (_slot(state, layer, 4, "running_var") > 0.1).all()  # grid 16: not clamped
    out = capsys.readouterr().out
    assert f"clamped variances: {channels} of {report.num_variances}" in out
    assert "pillar size 0.333333 m, grid 48 x 48" in out and "pillar size 1 m, grid 16 x 16" in out
    meta = load_meta(tmp_path / "s")
    assert meta.extra["synthesis"][-1]["clamped_variances"] == channels


# ----------------------------------------------------------------------------- refusals


def test_refusals_explain_themselves(tmp_path) -> None:
    _quadratic_checkpoint(tmp_path / "m")
    with pytest.raises(SynthesisError, match="not a whole multiple of the network stride 8; nearest valid grids: 48 or 56"):
        synthesize(tmp_path / "m", [50], tmp_path / "s")
    with pytest.raises(SynthesisError, match="nearest valid grids: 8$"):
        synthesize(tmp_path / "m", [3], tmp_path / "s")
    with pytest.raises(SynthesisError, match=r"already holds grid 64 \(pillar size 0.25 m, trained\)"):
        synthesize(tmp_path / "m", [48, 64], tmp_path / "s")
    with pytest.raises(SynthesisError, match="grid 48 is asked for twice"):
        synthesize(tmp_path / "m", [48, 48], tmp_path / "s")
    with pytest.raises(SynthesisError, match="positive whole number"):
        synthesize(tmp_path / "m", [0], tmp_path / "s")
    with pytest.raises(SynthesisError, match="no grids given"):
        synthesize(tmp_path / "m", [], tmp_path / "s")
    with pytest.raises(SynthesisError, match="overwrite the input"):
        synthesize(tmp_path / "m", [48], tmp_path / "m.safetensors")
    with pytest.raises(SynthesisError, match="comma-separated whole numbers"):
        parse_grids("48,0.5")
    assert not checkpoint_paths(tmp_path / "s")[0].exists()
    # a grid held as a synthesized slot is refused too
    synthesize(tmp_path / "m", [48], tmp_path / "s")
    with pytest.raises(SynthesisError, match=r"already holds grid 48 \(pillar size 0.333333 m, synthesized\)"):
        synthesize(tmp_path / "s", [48], tmp_path / "s2")


def test_two_trained_resolutions_or_shared_bn_are_refused(tmp_path) -> None:
    _quadratic_checkpoint(tmp_path / "two", TINY | {"pillar_sizes": [0.25, 0.5]})
    with pytest.raises(SynthesisError, match="quadratic.*at least three trained resolutions; this checkpoint has 2"):
        synthesize(tmp_path / "two", [48], tmp_path / "s")
    plain = Detector(ModelConfig.model_validate(TINY))
    save_checkpoint(tmp_path / "plain", plain)
    with pytest.raises(SynthesisError, match="shared by all resolutions"):
        synthesize(tmp_path / "plain", [48], tmp_path / "s")


def test_voxel_models_are_refused_unless_forced(tmp_path) -> None:
    coeffs = _quadratic_checkpoint(tmp_path / "cp", CENTERPOINT)
    with pytest.raises(SynthesisError, match="centerpoint is voxel-based.*paper found.*--force"):
        synthesize(tmp_path / "cp", [48], tmp_path / "s")
    report = synthesize(tmp_path / "cp", [48], tmp_path / "s", force=True)
    assert report.added[0].grid == [48, 48, 30]
    layer = next(k[0] for k in coeffs if k[0].startswith("sparse_backbone"))
    _, state, _ = load_checkpoint(tmp_path / "s")
    want = _quad(coeffs[layer, "weight"], 48 * 48)
    assert torch.allclose(_slot(state, layer, 3, "weight").double(), want, atol=1e-5)
    assert build_from_checkpoint(tmp_path / "s").resolutions[3].synthesized


def test_damaged_checkpoints_give_the_checkpoint_error(tmp_path, monkeypatch) -> None:
    _quadratic_checkpoint(tmp_path / "m")
    weights, js = checkpoint_paths(tmp_path / "m")

    def refuse(*args, **kwargs):
        raise AssertionError("unpickling was attempted")

    monkeypatch.setattr(torch, "load", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    synthesize(tmp_path / "m", [48], tmp_path / "ok")  # reads without unpickling
    good = weights.read_bytes()
    weights.write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match=r"m\.safetensors.*sha256"):
        synthesize(tmp_path / "m", [48], tmp_path / "s")
    weights.write_bytes(good)
    js.write_text("{truncated")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        synthesize(tmp_path / "m", [48], tmp_path / "s")


# ----------------------------------------------------------------------------- end to end


def test_trained_then_synthesized_model_runs_at_the_new_resolution(tmp_path) -> None:
    run = RunConfig.model_validate(
        {"model": TINY, "train": {"epochs": 1, "batch_size": 2, "checkpoint_every": 100}}
    )
    result = train(run, tmp_path / "run", frames_train=random_frames(2, seed=5), progress=False)
    report = synthesize(result.checkpoint, [48, 16], tmp_path / "s")
    model = build_from_checkpoint(tmp_path / "s")
    assert [r.synthesized for r in model.resolutions] == [False] * 3 + [True] * 2
    check_compatible(load_meta(tmp_path / "s"), run.effective().model)  # trained slots only
    chosen = set_resolution(model, report.added[0].pillar_size)
    assert chosen.grid.shape == (48, 48, 1) and active_slot(model) == 3
    g = torch.Generator().manual_seed(0)
    pts = [torch.rand(500, 5, generator=g) * torch.tensor([16, 16, 4, 1, 0])
           - torch.tensor([8, 8, 3, 0, 0])]  # fmt: skip
    out = model(pts)
    assert out.tasks[0].heatmap.shape[-2:] == (48 // model.output_stride,) * 2
    assert all(torch.isfinite(t.heatmap).all() for t in out.tasks)
    dets = model.run_post(out)
    assert len(dets) == 1 and dets[0].boxes.shape[1] == 9
    # the figure data: trained slots are the channel means of the trained tensors
    means = bn_parameter_means(tmp_path / "s")
    _, state, _ = load_checkpoint(result.checkpoint)
    layer = means.layers[0]
    for slot in range(3):
        want = float(_slot(state, layer, slot, "running_var").double().mean())
        assert means.values["running_var"][0, slot] == pytest.approx(want)
    assert means.values["weight"].shape == (len(means.layers), 5)
    assert list(means.areas) == [6400, 4096, 1024, 2304, 256]
    png = plot_bn_parameters(means, tmp_path / "fig" / "bn.png", max_layers=4)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_pick_layers_spreads_the_subset() -> None:
    names = [f"l{i}" for i in range(10)]
    assert pick_layers(names, 3) == ["l0", "l4", "l9"] or pick_layers(names, 3) == ["l0", "l5", "l9"]
    assert pick_layers(names[:2], 6) == names[:2]
    with pytest.raises(ValueError, match="max_layers"):
        pick_layers(names, 0)


def test_synthesized_metadata_is_plain_json(tmp_path) -> None:
    _quadratic_checkpoint(tmp_path / "m")
    synthesize(tmp_path / "m", [48], tmp_path / "s")
    data = json.loads(checkpoint_paths(tmp_path / "s")[1].read_text())
    assert data["resolution_aware_bn"] is True
    assert data["resolutions"][-1] == {"pillar_size": 16 / 48, "grid": [48, 48, 1], "synthesized": True}
    assert data["extra"]["synthesis"][0]["grids"] == [48]
