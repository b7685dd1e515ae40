"""Timing of a detector's four stages (``pfe``, ``sparse``, ``dense``, ``post``) and, on
request, of every sparse conv layer.

Every clock read is preceded by a device synchronisation when the model runs on CUDA (kernels
are asynchronous; without it a stage's time would land in the next one). The clock is
``time.perf_counter``. Per-layer timing installs forward hooks only for the timed call and
removes them afterwards, so a plain :func:`time_stages` adds four clock reads and nothing else.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from mural.ops.sparse import SparseTensor, sparse_convs
from mural.types import Detections, PointCloud, Resolution, StageTimes

Clock = Callable[[], float]


@dataclass(frozen=True)
class LayerTiming:
    """One sparse conv's forward: its name, active sites in and out, seconds."""

    name: str
    num_in: int
    num_out: int
    seconds: float


@dataclass(frozen=True)
class TimedRun:
    """The result of one timed frame."""

    detections: Detections
    times: StageTimes
    layers: tuple[LayerTiming, ...] = ()  # empty unless per-layer timing was asked for
    bev_shape: tuple[int, ...] = ()  # (B, C, H, W) of the dense stage's input
    bev: torch.Tensor | None = None  # that input itself, when asked for (keep_bev=True)


def model_device(model: nn.Module) -> torch.device:
    p = next(model.parameters(), None)
    return p.device if p is not None else torch.device("cpu")


def apply_resolution(model: nn.Module, resolution: Resolution) -> None:
    """Switch ``model`` to ``resolution``: its ``set_resolution`` where it has one (models with
    resolution-aware BN pick the BN slot too), else ``set_grid``."""
    set_resolution = getattr(model, "set_resolution", None)
    if callable(set_resolution):
        set_resolution(resolution)
    else:
        model.set_grid(resolution.grid)  # type: ignore[operator]


def synchronizer(device: torch.device) -> Callable[[], None]:
    """A function that waits for ``device``'s queued work (a no-op on CPU)."""
    if device.type == "cuda":
        return lambda: torch.cuda.synchronize(device)
    return lambda: None


def cloud_tensor(cloud: PointCloud, device: torch.device) -> torch.Tensor:
    if not isinstance(cloud, PointCloud):
        raise TypeError(f"expected a mural.types.PointCloud, got {type(cloud).__name__}")
    return torch.from_numpy(cloud.points).to(device)


@torch.no_grad()
def run_timed(
    model: nn.Module, cloud: PointCloud, *, per_layer: bool = False, keep_bev: bool = False
) -> TimedRun:
    """Run ``model`` (a :class:`mural.models.detector.Detector`) on ``cloud``, timing stages.

    The model runs at whatever grid it is set to. ``per_layer=True`` also times each sparse
    conv (with a synchronisation around each, which on a GPU slows the sparse stage a little).
    """
    device = model_device(model)
    sync = synchronizer(device)
    points = [cloud_tensor(cloud, device)]
    clock = time.perf_counter
    with _layer_hooks(model, sync, clock, per_layer) as layers:
        sync()
        t0 = clock()
        pfe = model.run_pfe(points)
        sync()
        t1 = clock()
        bev = model.run_sparse(pfe)
        sync()
        t2 = clock()
        head = model.run_dense(bev)
        sync()
        t3 = clock()
        dets = model.run_post(head)
        sync()
        t4 = clock()
    times = StageTimes(pfe=t1 - t0, sparse=t2 - t1, dense=t3 - t2, post=t4 - t3)
    return TimedRun(dets[0], times, tuple(layers), tuple(bev.shape), bev if keep_bev else None)


def time_stages(model: nn.Module, cloud: PointCloud) -> tuple[Detections, StageTimes]:
    """(detections, stage times) of one frame; see :func:`run_timed`."""
    run = run_timed(model, cloud)
    return run.detections, run.times


@contextmanager
def _layer_hooks(
    model: nn.Module, sync: Callable[[], None], clock: Clock, enabled: bool
) -> Iterator[list[LayerTiming]]:
    out: list[LayerTiming] = []
    if not enabled:
        yield out
        return
    backbone = getattr(model, "sparse_backbone", None)
    convs = sparse_convs(backbone) if backbone is not None else []
    handles = []
    for name, conv in convs:
        handles.append(conv.register_forward_pre_hook(_pre_hook(sync, clock)))
        handles.append(conv.register_forward_hook(_post_hook(name, sync, clock, out)))
    try:
        yield out
    finally:
        for h in handles:
            h.remove()


def _pre_hook(sync: Callable[[], None], clock: Clock) -> Callable[..., None]:
    def hook(module: nn.Module, args: tuple[Any, ...]) -> None:
        sync()
        module._mural_t0 = clock()  # type: ignore[assignment]

    return hook


def _post_hook(
    name: str, sync: Callable[[], None], clock: Clock, out: list[LayerTiming]
) -> Callable[..., None]:
    def hook(module: nn.Module, args: tuple[Any, ...], result: Any) -> None:
        sync()
        elapsed = clock() - module._mural_t0  # type: ignore[operator]
        x = args[0]
        n_in = x.num_active if isinstance(x, SparseTensor) else -1
        n_out = result.num_active if isinstance(result, SparseTensor) else -1
        out.append(LayerTiming(name, n_in, n_out, elapsed))

    return hook
