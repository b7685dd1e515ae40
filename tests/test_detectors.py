"""The three detectors: built from every shipped config, run at each resolution, switch grids."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from mural.models.detector import Detector
from mural.train.config import load_run_config
from mural.types import GridError, GridSpec

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))
SYNTH = [p for p in CONFIGS if "synth" in p.stem]
# Paper-scale configs at their full grids (up to 1024 x 1024) take minutes on 2 cores: slow.
# test_train.py runs every config at the coarsest size on a cropped range in the default run.
ALL_SCALES = [
    pytest.param(p, id=p.stem, marks=[pytest.mark.slow] if "synth" not in p.stem else [])
    for p in CONFIGS
]


def _points(n: int, rng: np.random.Generator, r: tuple[float, ...]) -> torch.Tensor:
    lo = [r[0], r[1], r[2] + 0.5, 0.0, 0.0]
    hi = [r[3], r[4], r[2] + 4.0, 255.0, 0.45]
    return torch.from_numpy(rng.uniform(lo, hi, (n, 5)).astype(np.float32))


def _car(x: float, y: float) -> np.ndarray:
    return np.array([[x, y, -1.0, 4.5, 1.9, 1.7, 0.4, 2.0, 0.0]], np.float32)


@pytest.mark.parametrize("path", ALL_SCALES)
def test_config_builds_and_trains_one_step(path: Path) -> None:
    """Every config (synth and paper scale) runs forward + backward at its finest and
    coarsest resolution with one set of weights, giving finite losses and gradients."""
    torch.manual_seed(0)
    cfg = load_run_config(path).model
    model = Detector(cfg)
    rng = np.random.default_rng(0)
    points = [_points(3000, rng, cfg.point_range) for _ in range(2)]
    for size in (cfg.pillar_sizes[0], cfg.pillar_sizes[-1]):
        model.set_grid(cfg.grid_for(size))
        model.zero_grad()
        out = model(points)
        nx, ny, _ = cfg.grid_for(size).shape
        s = model.output_stride
        assert out.tasks[0].heatmap.shape[-2:] == (ny // s, nx // s)
        losses = model.loss(out, [_car(5, 3), _car(-8, 2)], [["car"], ["car"]])
        assert torch.isfinite(losses.total)
        losses.total.backward()
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads)


def test_predict_returns_detections_per_sample() -> None:
    cfg = load_run_config(SYNTH[0]).model
    model = Detector(cfg).eval()
    rng = np.random.default_rng(1)
    dets = model.predict([_points(2000, rng, cfg.point_range) for _ in range(3)])
    assert len(dets) == 3
    for d in dets:
        assert d.boxes.shape[1] == 9 and len(d.scores) == len(d.labels) == len(d.boxes)


def test_empty_cloud_gives_no_crash() -> None:
    cfg = load_run_config(SYNTH[0]).model
    model = Detector(cfg).eval()
    dets = model.predict([torch.zeros((0, 5))])
    assert len(dets) == 1


def test_grid_off_the_stride_is_refused() -> None:
    cfg = load_run_config(SYNTH[0]).model
    model = Detector(cfg)
    bad = GridSpec.from_grid(cfg.point_range, model.total_stride * 10 + 4)
    with pytest.raises(GridError, match="multiple of the network stride"):
        model.set_grid(bad)


@pytest.mark.parametrize("chunk_bytes", [None, 4096])
@pytest.mark.parametrize("channels", [[32], [16, 32]])
def test_pillar_feature_net_eval_fusion_matches_plain_layers(
        channels: list[int], chunk_bytes: int | None, monkeypatch: pytest.MonkeyPatch) -> None:
    """In eval the PFE folds BatchNorm into the matmul and moves the last ReLU after the max;
    its output must equal Linear -> BatchNorm -> ReLU -> max run layer by layer, for the
    active slot of a resolution-aware norm too, and when the last layer runs in chunks of
    points (4096 bytes: 32 rows of 32 channels, so pillars span chunks)."""
    import mural.models.encoders as encoders
    from mural.models.encoders import PillarFeatureNet
    from mural.models.norm import make_resolution_aware, set_resolution
    from mural.ops.voxelize import decorate, scatter_to_cells, voxelize

    if chunk_bytes is not None:
        monkeypatch.setattr(encoders, "PFE_CHUNK_BYTES", chunk_bytes)
    torch.manual_seed(0)
    cfg = load_run_config(SYNTH[0]).model
    pfe = make_resolution_aware(PillarFeatureNet(5, channels), 2)
    for m in pfe.modules():  # non-trivial statistics in every slot
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)
            m.weight.data.uniform_(-1, 1)
            m.bias.data.uniform_(-1, 1)
    set_resolution(pfe, 1)
    pfe.eval()
    vox = voxelize([_points(4000, np.random.default_rng(1), cfg.point_range)], cfg.grid_for(0.5))
    with torch.no_grad():
        fused = pfe(vox)
        feats = decorate(vox, pfe.decoration)
        x = feats.features
        for linear, norm in zip(pfe.linears, pfe.norms, strict=True):
            x = torch.relu(norm(linear(x)))
            pooled = scatter_to_cells(x, feats.cell, vox.num_cells, "max")
            x = torch.cat([x, pooled.index_select(0, feats.cell)], dim=1)
    assert fused.shape == pooled.shape
    torch.testing.assert_close(fused, pooled, rtol=1e-4, atol=1e-5)
