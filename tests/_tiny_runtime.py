"""A tiny multi-resolution PillarNet with a deterministic latency model, for the runtime,
VALO, deadline-protocol and closed-loop tests (built in seconds; no trained weights)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from mural.anytime.calibrate import calibrate
from mural.anytime.latency import LatencyModel, Quadratic, ResolutionLatency
from mural.models.config import ModelConfig
from mural.models.detector import Detector
from mural.models.multires import make_multires, trained_resolutions
from mural.types import GridSpec, PointCloud, Resolution, StageTimes

RANGE = (-16.0, -16.0, -3.0, 16.0, 16.0, 3.0)


def tiny_config() -> ModelConfig:
    return ModelConfig(
        name="tiny_runtime", arch="pillarnet", point_range=RANGE, pillar_sizes=[0.25, 0.4, 0.5],
        pfe={"channels": [8]}, sparse={"channels": [8, 16, 16, 16]},
        bev={"layer_nums": [1], "layer_strides": [1], "num_filters": [16],
             "upsample_factors": [2.0], "num_upsample_filters": [16]},
        head={"shared_channels": 8, "head_channels": 8},
    )


def random_cloud(n: int, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-16, -16, -2, 0, 0], [16, 16, 2, 1, 0], (n, 5)).astype(np.float32)
    return PointCloud.from_array(pts)


def build_tiny(folder: Path) -> tuple[Detector, LatencyModel]:
    """Three trained pillar sizes and one synthesized (0.333 m), calibrated on 5 samples."""
    torch.manual_seed(0)
    cfg = tiny_config()
    model = Detector(cfg)
    synth = Resolution(GridSpec.from_grid(RANGE, 96, stride=model.total_stride), synthesized=True)
    make_multires(model, trained_resolutions(cfg) + [synth])
    model.eval()
    clouds = [random_cloud(1000 + 1500 * i, i) for i in range(3)]
    latency = calibrate(model, None, clouds, num_samples=5, out_path=folder / "latency.json",
                        progress=False, warmup=1, plots=False)
    return model, deterministic_latency(latency)


def _linear(c0: float, c1: float, like: Quadratic) -> Quadratic:
    return dataclasses.replace(like, coeffs=(0.0, c1, c0))


def _deterministic_entry(e: ResolutionLatency) -> ResolutionLatency:
    """Fixed, increasing costs in place of five noisy measurements: the logic under test
    (scheduling, deadlines, VALO's tiles) must not depend on how loaded the machine was."""
    area = e.resolution.grid.num_bev_cells
    pfe = _linear(1e-3, 2e-6, e.pfe)
    layers = tuple(dataclasses.replace(lf, fit=_linear(1e-4, 1e-6, lf.fit)) for lf in e.layers)
    other = _linear(0.0, 1e-7, e.sparse_other) if e.sparse_other is not None else None
    dense, post = 2e-6 * area, 1e-3
    x = e.pfe.x_max
    sparse = sum(lf.fit(x) for lf in layers) + (other(x) if other else 0.0)
    stage = StageTimes(pfe=pfe(x), sparse=sparse, dense=dense, post=post)
    full = max(e.dense_p99_by_width, default=1)
    widths = {w: dense * w / full for w in e.dense_p99_by_width}
    return dataclasses.replace(e, pfe=pfe, layers=layers, sparse_other=other, stage_p99=stage,
                               e2e_p99=stage.total, e2e_min=0.5 * stage.total,
                               dense_p99_by_width=widths,
                               dco_dense_p99=0.8 * dense, dco_post_p99=2 * post)


def deterministic_latency(latency: LatencyModel) -> LatencyModel:
    return dataclasses.replace(latency, entries=[_deterministic_entry(e) for e in latency.entries])
