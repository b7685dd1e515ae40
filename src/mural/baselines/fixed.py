"""The fixed-resolution baseline: one model at one pillar size, under the same protocol.

It always runs, at its one resolution, with no scheduling, no dense-CNN optimisation and no
forecasting (a plain detector); its result may be late, and the deadline protocol then
discards it. It is an :class:`~mural.anytime.runtime.AnytimeDetector` with one candidate, so
timing (measured or emulated), the trace and the never-raise guarantee are the same code.
"""

from __future__ import annotations

import time

from torch import nn

from mural.anytime.latency import LatencyModel
from mural.anytime.runtime import AnytimeDetector, Clock, RuntimeOptions
from mural.models.multires import resolution_index, resolutions_of
from mural.types import Resolution


def fixed_options(timing: str = "measured", seed: int = 0, noise_sigma: float = 0.05,
                  emulate_device_factor: float = 1.0) -> RuntimeOptions:
    return RuntimeOptions(
        scheduler="dynamic", use_synthesized=True, dense_opt=False, forecasting=False,
        region_drop=False, predictor="wcet", timing=timing, noise_sigma=noise_sigma,
        emulate_device_factor=emulate_device_factor, seed=seed,
    )


def fixed_detector(
    model: nn.Module,
    resolution: float | Resolution | None = None,
    latency: LatencyModel | None = None,
    *,
    timing: str = "measured",
    seed: int = 0,
    noise_sigma: float = 0.05,
    emulate_device_factor: float = 1.0,
    clock: Clock = time.perf_counter,
    name: str | None = None,
) -> AnytimeDetector:
    """``model`` at ``resolution`` (a pillar size or Resolution; default its finest trained
    slot). ``latency`` is needed for emulated timing only."""
    table = resolutions_of(model)
    if resolution is None:
        trained = [r for r in table if not r.synthesized] or table
        res = min(trained, key=lambda r: r.pillar_size)
    else:
        res = table[resolution_index(model, resolution)]
    opts = fixed_options(timing, seed, noise_sigma, emulate_device_factor)
    return AnytimeDetector(model, latency, opts, resolutions=[res], clock=clock,
                           name=name or f"fixed-{res.name}")
