"""Multi-resolution training (the MURAL scheme) with atomic checkpoints, exact resume and DDP.

Each optimizer step takes one augmented batch and runs one forward per trained pillar size
(``detector.set_grid(model.grid_for(size))``, forward, loss), sums the losses, and makes ONE
backward and ONE AdamW step under OpenPCDet's one-cycle schedule, with gradient clipping.
A single-resolution run is the same loop with one size. ``on_resolution(model, index, size)``
is called before each resolution's forward: the seam where resolution-aware batch norm
switches its slot.

With several resolutions and no ``shared_bn``, every BatchNorm is made resolution-aware
(:func:`mural.models.multires.make_multires`, before the optimizer is built) and slot
``index`` is switched on before resolution ``index``'s forward, so each slot sees only its
own resolution. ``shared_bn=True`` keeps plain BatchNorm (the paper's ablation).

Output folder::

    OUT/run_config.json                 the effective run config
    OUT/log.jsonl                       one line per step (appended and flushed)
    OUT/checkpoints/step_NNNNNNNN/      model.{safetensors,json} + state.{safetensors,json}
    OUT/checkpoints/latest              name of the newest complete checkpoint folder
    OUT/model.{safetensors,json}        the final weights

A checkpoint folder is complete before ``latest`` points at it, so a run killed at any moment
resumes from the last complete one (weights, optimizer, step, epoch, RNG states); the data
order and augmentation are functions of (seed, epoch, index), so nothing is lost or repeated.

Run on several processes with ``torchrun --nproc_per_node N -m mural.train.trainer CONFIG OUT``
(gloo on CPU, nccl on CUDA); only rank 0 writes files.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import ConcatDataset, DataLoader, DistributedSampler
from tqdm import tqdm

from mural.atomic import atomic_write_json, atomic_write_text
from mural.config import parse_config
from mural.data.dataset import Batch, FrameDataset, cache_frames, cache_key, collate, load_cached
from mural.models.checkpoint import (
    CheckpointError,
    CheckpointMeta,
    check_compatible,
    check_slots,
    load_checkpoint,
    load_state_strict,
    load_tree,
    save_checkpoint,
    save_tree,
)
from mural.models.detector import Detector
from mural.models.multires import make_multires
from mural.models.norm import is_resolution_aware
from mural.models.norm import set_resolution as set_norm_slot
from mural.train.config import RunConfig, load_run_config
from mural.train.freeze import freeze_except, train_mode
from mural.train.schedule import OneCycle
from mural.types import Frame, GridSpec

OnResolution = Callable[[nn.Module, int, float], None]
LOSS_PARTS = ("heatmap", "regression", "total")
LATEST = "latest"


class TrainingDiverged(RuntimeError):
    """The loss or the gradient norm became NaN or inf; the weights were not updated."""

    def __init__(self, message: str, step: int, losses: dict[str, Any]) -> None:
        super().__init__(message)
        self.step = step
        self.losses = losses


@dataclass
class TrainResult:
    model: Detector  # the trained detector (unwrapped), on the training device
    steps: int  # optimizer steps done in all (resumed ones included)
    total_steps: int
    resumed_from: int  # step of the checkpoint resumed from, 0 for a fresh run
    losses: dict[str, Any]  # the last step's losses (sum and per resolution)
    out_dir: Path
    checkpoint: Path  # the final weights, OUT/model.safetensors
    log_path: Path
    seconds: float


# ----------------------------------------------------------------------------- distributed


@dataclass(frozen=True)
class DistInfo:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    initialized_here: bool

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def pick_device(local_rank: int = 0) -> torch.device:
    if torch.cuda.is_available():
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    return torch.device("cpu")


def setup_distributed() -> DistInfo:
    """Join the process group torchrun describes (RANK, WORLD_SIZE, LOCAL_RANK), if any."""
    here = False
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if torch.cuda.is_available():
            torch.cuda.set_device(pick_device(local))
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        here = True
    if dist.is_initialized():
        rank, world = dist.get_rank(), dist.get_world_size()
        local = int(os.environ.get("LOCAL_RANK", str(rank)))
    else:
        rank, world, local = 0, 1, 0
    return DistInfo(rank, world, local, pick_device(local), here)


def _barrier(info: DistInfo) -> None:
    if info.distributed:
        dist.barrier()


# ----------------------------------------------------------------------------- the loss


class MultiResolutionLoss(nn.Module):
    """Sum of the detector's losses over every trained resolution for one batch.

    Wrapping the whole multi-resolution pass in one module makes it one DDP forward, so DDP
    sees one forward and one backward per step however many resolutions there are.
    """

    def __init__(
        self, detector: Detector, sizes: Sequence[float], on_resolution: OnResolution | None
    ) -> None:
        super().__init__()
        self.detector = detector
        self.sizes = [float(s) for s in sizes]
        self.grids: list[GridSpec] = [detector.config.grid_for(s) for s in self.sizes]
        self.on_resolution = on_resolution

    def forward(
        self,
        points: list[torch.Tensor],
        boxes: list[torch.Tensor],
        names: list[list[str]],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(summed loss, (R, 3) detached heatmap/regression/total per resolution)."""
        total = points[0].new_zeros(())
        parts = []
        for i, (size, grid) in enumerate(zip(self.sizes, self.grids, strict=True)):
            if self.on_resolution is not None:
                self.on_resolution(self.detector, i, size)
            self.detector.set_grid(grid)
            losses = self.detector.loss(self.detector(points), boxes, names)
            total = total + losses.total
            parts.append(torch.stack([losses.heatmap, losses.regression, losses.total]).detach())
        return total, torch.stack(parts)


# ----------------------------------------------------------------------------- data


def frames_from_config(run: RunConfig, out_dir: Path, info: DistInfo) -> Sequence[Frame]:
    """The training frames a run config names: a source on disk, or simulated scenes read
    from (and on first use written to) the frame cache; then the frames of its extra caches."""
    base = _base_frames(run, out_dir, info)
    if not run.data.extra_caches:
        return base
    # indexable and sized, all FrameDataset needs
    extra = [load_cached(c) for c in run.data.extra_caches]
    return ConcatDataset([base, *extra])  # type: ignore[list-item,return-value]


def _base_frames(run: RunConfig, out_dir: Path, info: DistInfo) -> Sequence[Frame]:
    data = run.data
    if data.path is not None:
        from mural.data.sources import open_source

        return open_source(data.path, data.split, data.sweeps)  # type: ignore[return-value]
    from mural.data.sim import iter_frames, load_recipe
    recipe = load_recipe(data.recipe)
    folder = Path(data.cache_dir) if data.cache_dir else out_dir / "frame_cache"
    key = {
        "recipe": recipe.model_dump(mode="json"),
        "seeds": list(data.seeds),
        "keyframes_per_scene": data.keyframes_per_scene,
    }
    if info.is_main and cache_key(folder) != key:
        print(f"simulating {len(data.seed_range)} scenes into the frame cache {folder}",
              file=sys.stderr)  # fmt: skip
        cache_frames(iter_frames(recipe, data.seed_range, data.keyframes_per_scene), folder, key)
    _barrier(info)
    return load_cached(folder)


def epoch_batches(
    dataset: FrameDataset, batch_size: int, epoch: int, seed: int, info: DistInfo
) -> list[list[int]]:
    """This process's batches of ``epoch``: DistributedSampler's shuffled shard, chunked."""
    sampler = DistributedSampler(
        dataset, num_replicas=info.world_size, rank=info.rank, shuffle=True, seed=seed
    )
    sampler.set_epoch(epoch)
    idx = list(sampler)
    return [idx[i : i + batch_size] for i in range(0, len(idx), batch_size)]


def steps_per_epoch(num_frames: int, batch_size: int, world_size: int) -> int:
    return math.ceil(math.ceil(num_frames / world_size) / batch_size)


# ----------------------------------------------------------------------------- state


def _rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(
        ("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    )
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state["cuda"]))


class RunFolder:
    """The files of one training run (see the module docstring)."""

    def __init__(self, out_dir: Path) -> None:
        self.root = out_dir
        self.checkpoints = out_dir / "checkpoints"
        self.log = out_dir / "log.jsonl"
        self.final = out_dir / "model.safetensors"
        self.config = out_dir / "run_config.json"

    def latest(self) -> Path | None:
        pointer = self.checkpoints / LATEST
        if not pointer.is_file():
            return None
        folder = self.checkpoints / pointer.read_text().strip()
        if not folder.is_dir():
            raise CheckpointError(f"{pointer} names {folder}, which does not exist")
        return folder

    def save(self, model: Detector, state: dict[str, Any], step: int, extra: dict[str, Any],
             keep: int) -> Path:  # fmt: skip
        folder = self.checkpoints / f"step_{step:08d}"
        if folder.exists():
            shutil.rmtree(folder)
        save_checkpoint(folder / "model", model, extra, step=step)
        save_tree(folder / "state", state)
        atomic_write_text(self.checkpoints / LATEST, folder.name + "\n")
        self._prune(keep, folder)
        return folder

    def _prune(self, keep: int, newest: Path) -> None:
        done = sorted(p for p in self.checkpoints.glob("step_*") if p.is_dir())
        for old in done[:-keep]:
            if old != newest:
                shutil.rmtree(old, ignore_errors=True)

    def truncate_log(self, step: int) -> None:
        """Drop log lines after ``step`` (written after the checkpoint a resume starts from)."""
        if not self.log.is_file():
            return
        kept = []
        for line in self.log.read_text().splitlines():
            try:
                if json.loads(line)["step"] <= step:
                    kept.append(line)
            except (json.JSONDecodeError, KeyError, TypeError):
                continue  # a line cut short by the kill
        atomic_write_text(self.log, "".join(k + "\n" for k in kept))


# ----------------------------------------------------------------------------- the run


@dataclass
class _Setup:
    run: RunConfig  # effective: model.pillar_sizes are the trained sizes
    info: DistInfo
    folder: RunFolder
    detector: Detector
    optimizer: torch.optim.Optimizer
    schedule: OneCycle
    dataset: FrameDataset
    per_epoch: int
    step: int


def _checked_latest(folder: RunFolder, resume: bool) -> Path | None:
    """The checkpoint to resume from (None: a fresh run), or why ``resume`` does not fit the
    folder."""
    latest = folder.latest()
    if resume and latest is None:
        raise CheckpointError(f"{folder.root}: nothing to resume (no {folder.checkpoints / LATEST})")
    if not resume and latest is not None:
        raise CheckpointError(
            f"{folder.root} already holds a training run ({latest.name}); resume it or use "
            "another output folder"
        )
    return latest


def _build(run: RunConfig, frames: Sequence[Frame], folder: RunFolder, latest: Path | None,
           info: DistInfo, shared_bn: bool = False) -> _Setup:  # fmt: skip
    """The run's model, optimizer, schedule and data, resumed from ``latest`` if given."""
    t = run.train
    torch.manual_seed(t.seed)
    np.random.seed(t.seed)
    random.seed(t.seed)
    detector = Detector(run.model).to(info.device)
    multires = len(run.resolutions) > 1 and not shared_bn
    if t.init_from is not None and latest is None:
        _init_weights(detector, Path(t.init_from), run, multires)
    elif multires:
        # before the optimizer is built: it must hold the per-slot BatchNorm parameters
        make_multires(detector)
    params = detector.parameters() if t.train_only is None else freeze_except(detector, t.train_only)
    optimizer = torch.optim.AdamW(
        params, lr=t.lr / t.div_factor, betas=(t.moms[0], t.beta2),
        weight_decay=t.weight_decay,
    )  # fmt: skip
    dataset = FrameDataset(frames, run.model.class_names, t.augment, t.seed)
    per_epoch = steps_per_epoch(len(dataset), t.batch_size, info.world_size)
    schedule = OneCycle(t.epochs * per_epoch, t.lr, t.div_factor, t.pct_start, t.moms)
    step = 0
    if latest is not None:
        step = _restore(latest, run, detector, optimizer, schedule.total_steps)
    return _Setup(run, info, folder, detector, optimizer, schedule, dataset, per_epoch, step)


def _init_weights(detector: Detector, path: Path, run: RunConfig, multires: bool) -> None:
    """Start from a checkpoint's weights, then give a multi-resolution run its slots.

    A plain-BN checkpoint is loaded before any resolution-aware BN is added, so that
    :func:`make_multires` copies its BatchNorm into every slot (the drop-in path). A
    resolution-aware one (continuing a MURAL model on new data or a new schedule) must have
    every trained slot among the run's pillar sizes; a run size that is one of its
    synthesized slots starts from that slot (training a resolution the model so far only
    synthesized), and its other synthesized slots are left out.
    """
    source = f"train.init_from {path}"
    _, weights, meta = load_checkpoint(path)
    trained = [r.pillar_size for r in meta.resolutions if not r.synthesized]
    sizes = run.model.model_copy(update={"pillar_sizes": trained})
    check_compatible(meta, sizes, source)  # arch, classes, range; the sizes may differ
    if not meta.resolution_aware_bn:
        load_state_strict(detector, weights, source)
        if multires:
            make_multires(detector)
        return
    target = _slot_targets(meta, run.resolutions)
    trained_slots = {k for k, r in enumerate(meta.resolutions) if not r.synthesized}
    if (not multires or not trained_slots <= target.keys()
            or len(set(target.values())) != len(run.resolutions)):
        synthesized = [r.pillar_size for r in meta.resolutions if r.synthesized]
        raise CheckpointError(
            f"{source} has resolution-aware BatchNorm trained at {sorted(trained)} (synthesized "
            f"at {sorted(synthesized)}); it can only start a multi-resolution run with "
            f"resolution-aware BatchNorm at every trained size, plus any synthesized ones (this "
            f"run: {run.resolutions}{', shared BN' if len(run.resolutions) > 1 else ''}); start "
            "from a single-resolution checkpoint instead"
        )
    make_multires(detector)
    load_state_strict(detector, _renumber_slots(weights, target), source)


def _index_of(size: float, sizes: Sequence[float]) -> int | None:
    """Where ``size`` is in ``sizes``, to float precision (a synthesized slot's pillar size is
    its range over its grid side, not the literal a config holds)."""
    return next((i for i, s in enumerate(sizes) if math.isclose(s, size, rel_tol=1e-6)), None)


def _slot_targets(meta: CheckpointMeta, sizes: Sequence[float]) -> dict[int, int]:
    """Checkpoint slot -> run slot, for every checkpoint slot whose pillar size the run trains."""
    out = {}
    for k, r in enumerate(meta.resolutions):
        i = _index_of(r.pillar_size, sizes)
        if i is not None:
            out[k] = i
    return out


def _renumber_slots(weights: dict[str, torch.Tensor],
                    target: dict[int, int]) -> dict[str, torch.Tensor]:  # fmt: skip
    """``weights`` with BatchNorm slot ``k`` renumbered to ``target[k]``; other slots dropped."""
    out = {}
    for key, value in weights.items():
        head, sep, rest = key.partition(".slots.")
        if not sep:
            out[key] = value
            continue
        slot, _, tail = rest.partition(".")
        if int(slot) in target:
            out[f"{head}.slots.{target[int(slot)]}.{tail}"] = value
    return out


def _restore(folder: Path, run: RunConfig, detector: Detector, optimizer: torch.optim.Optimizer,
             total_steps: int) -> int:  # fmt: skip
    config, weights, meta = load_checkpoint(folder / "model")
    check_compatible(meta, run.model, f"checkpoint {folder}")
    check_slots(meta, detector, f"checkpoint {folder}")
    load_state_strict(detector, weights, str(folder / "model.safetensors"))
    state = load_tree(folder / "state")
    if state["total_steps"] != total_steps:
        raise CheckpointError(
            f"checkpoint {folder}: the run had {state['total_steps']} steps in all, this one has "
            f"{total_steps} (epochs, batch size, data or number of processes changed)"
        )
    optimizer.load_state_dict(state["optimizer"])
    _set_rng_state(state["rng"])
    return int(state["step"])


def _reduce_mean(t: torch.Tensor, info: DistInfo) -> torch.Tensor:
    if info.distributed:
        t = t.clone()
        dist.all_reduce(t)
        t /= info.world_size
    return t


def _loss_record(total: float, parts: torch.Tensor, sizes: Sequence[float]) -> dict[str, Any]:
    per = {
        f"{s:.3f}": {k: float(v) for k, v in zip(LOSS_PARTS, row.tolist(), strict=True)}
        for s, row in zip(sizes, parts, strict=True)
    }
    return {"total": total, "per_resolution": per}


class _Trainer:
    def __init__(self, s: _Setup, on_resolution: OnResolution | None, shared_bn: bool) -> None:
        self.s = s
        self.shared_bn = shared_bn
        self.sizes = s.run.resolutions
        if is_resolution_aware(s.detector):
            on_resolution = _switching_slots(on_resolution)
        self.loss_module: nn.Module = MultiResolutionLoss(s.detector, self.sizes, on_resolution)
        if s.info.distributed:
            self.loss_module = DistributedDataParallel(
                self.loss_module,
                device_ids=[s.info.device.index] if s.info.device.type == "cuda" else None,
                find_unused_parameters=s.run.train.find_unused_parameters,
            )
        self.last_checkpoint: Path | None = s.folder.latest()
        self.saved_step = s.step if self.last_checkpoint is not None else -1
        self.losses: dict[str, Any] = {}

    def step(self, batch: Batch, step: int, epoch: int) -> dict[str, Any]:
        """One optimizer step (0-based ``step``); returns its log record."""
        s, t0 = self.s, time.perf_counter()
        dev = s.info.device
        lr, mom = s.schedule.apply(s.optimizer, step)
        s.optimizer.zero_grad(set_to_none=True)
        total, parts = self.loss_module(
            [p.to(dev, non_blocking=True) for p in batch.points],
            [b.to(dev, non_blocking=True) for b in batch.boxes],
            batch.names,
        )
        total.backward()
        norm = torch.nn.utils.clip_grad_norm_(s.detector.parameters(), s.run.train.grad_clip)
        # the same numbers on every rank (gradients are all-reduced; losses averaged here), so
        # every rank takes the same decision below
        mean_total = float(_reduce_mean(total.detach(), s.info))
        parts = _reduce_mean(parts, s.info).cpu()
        losses = _loss_record(mean_total, parts, self.sizes)
        if not (math.isfinite(mean_total) and math.isfinite(float(norm))):
            self._diverged(step + 1, epoch, losses, float(norm))
        s.optimizer.step()
        return {
            "step": step + 1, "epoch": epoch, "lr": lr, "beta1": mom, "loss": mean_total,
            "losses": losses["per_resolution"], "grad_norm": float(norm),
            "seconds": time.perf_counter() - t0, "time": time.time(),
        }  # fmt: skip

    def _diverged(self, step: int, epoch: int, losses: dict[str, Any], norm: float) -> None:
        kept = (
            f"the last good checkpoint is {self.last_checkpoint}"
            if self.last_checkpoint
            else "no checkpoint was written yet"
        )
        per = ", ".join(
            f"{size}: " + " ".join(f"{k}={v:.4g}" for k, v in d.items())
            for size, d in losses["per_resolution"].items()
        )
        raise TrainingDiverged(
            f"training diverged at step {step} (epoch {epoch}): loss {losses['total']:.4g}, "
            f"gradient norm {norm:.4g} ({per}); the weights were not updated and {kept}",
            step,
            losses,
        )

    def checkpoint(self, step: int, epoch: int) -> None:
        s = self.s
        if s.info.is_main:
            state = {
                "step": step, "epoch": epoch, "total_steps": s.schedule.total_steps,
                "world_size": s.info.world_size, "optimizer": s.optimizer.state_dict(),
                "rng": _rng_state(),
            }  # fmt: skip
            self.last_checkpoint = s.folder.save(
                s.detector, state, step, self.extra_meta(step, epoch), s.run.train.keep_checkpoints
            )
        self.saved_step = step
        _barrier(s.info)

    def extra_meta(self, step: int, epoch: int) -> dict[str, Any]:
        return {
            "epoch": epoch,
            "total_steps": self.s.schedule.total_steps,
            "shared_bn": self.shared_bn,
            "world_size": self.s.info.world_size,
            "run_config": self.s.run.model_dump(mode="json"),
        }


def _switching_slots(hook: OnResolution | None) -> OnResolution:
    """``hook`` preceded by switching every resolution-aware norm to slot ``index``."""

    def switch(model: nn.Module, index: int, size: float) -> None:
        set_norm_slot(model, index)
        if hook is not None:
            hook(model, index, size)

    return switch


def _loader(s: _Setup, epoch: int, skip: int) -> DataLoader:
    s.dataset.set_epoch(epoch)
    t = s.run.train
    batches = epoch_batches(s.dataset, t.batch_size, epoch, t.seed, s.info)[skip:]
    return DataLoader(
        s.dataset, batch_sampler=batches, collate_fn=collate, num_workers=t.num_workers
    )


def _open_log(s: _Setup) -> IO[str] | None:
    if not s.info.is_main:
        return None
    s.folder.root.mkdir(parents=True, exist_ok=True)
    s.folder.truncate_log(s.step)
    return open(s.folder.log, "a", encoding="utf-8")


def train(
    run_config: RunConfig,
    out_dir: str | Path,
    resume: bool = False,
    frames_train: Sequence[Frame] | None = None,
    progress: bool = True,
    on_resolution: OnResolution | None = None,
    shared_bn: bool = False,
) -> TrainResult:
    """Train ``run_config`` into ``out_dir``; ``frames_train`` default to the config's data.

    Raises :class:`TrainingDiverged` on a NaN/inf loss or gradient (the last good checkpoint
    is kept), :class:`~mural.models.checkpoint.CheckpointError` when ``resume`` finds nothing
    to resume or ``out_dir`` already holds a run and ``resume`` is False.
    """
    t_start = time.perf_counter()
    out = Path(out_dir)
    info = setup_distributed()
    run = run_config.effective()
    try:
        folder = RunFolder(out)
        latest = _checked_latest(folder, resume)  # before minutes of simulating the data
        frames = frames_train if frames_train is not None else frames_from_config(run, out, info)
        s = _build(run, frames, folder, latest, info, shared_bn)
        if info.is_main:
            atomic_write_json(s.folder.config, run.model_dump(mode="json"))
        trainer = _Trainer(s, on_resolution, shared_bn)
        resumed_from = s.step
        step = _run_epochs(s, trainer, progress)
        if trainer.saved_step != step:
            trainer.checkpoint(step, run.train.epochs)
        if info.is_main:
            save_checkpoint(
                s.folder.final, s.detector, trainer.extra_meta(step, run.train.epochs), step=step
            )
        _barrier(info)
        return TrainResult(
            s.detector, step, s.schedule.total_steps, resumed_from, trainer.losses, out,
            s.folder.final, s.folder.log, time.perf_counter() - t_start,
        )  # fmt: skip
    finally:
        if info.initialized_here:
            dist.destroy_process_group()


def _run_epochs(s: _Setup, trainer: _Trainer, progress: bool) -> int:
    step, total = s.step, s.schedule.total_steps
    train_mode(s.detector, s.run.train.train_only)
    bar = tqdm(
        total=total, initial=step, desc="train", unit="step", dynamic_ncols=True,
        disable=not (progress and s.info.is_main),
    )  # fmt: skip
    log = _open_log(s)
    try:
        for epoch in range(step // s.per_epoch, s.run.train.epochs):
            for batch in _loader(s, epoch, step - epoch * s.per_epoch):
                record = trainer.step(batch, step, epoch)
                step += 1
                trainer.losses = {"total": record["loss"], "per_resolution": record["losses"]}
                if log is not None:
                    log.write(json.dumps(record) + "\n")
                    log.flush()
                bar.update(1)
                bar.set_postfix(loss=f"{record['loss']:.3f}", lr=f"{record['lr']:.2e}")
                if step % s.run.train.checkpoint_every == 0:
                    trainer.checkpoint(step, epoch if step % s.per_epoch else epoch + 1)
    finally:
        bar.close()
        if log is not None:
            log.close()
    return step


# ----------------------------------------------------------------------------- entry points


def run_training(
    config_path: str | Path,
    out_dir: str | Path,
    resume: bool = False,
    resolutions_override: list[float] | None = None,
    shared_bn: bool = False,
    progress: bool = True,
    train_overrides: dict[str, Any] | None = None,
    data_overrides: dict[str, Any] | None = None,
    head_overrides: dict[str, Any] | None = None,
) -> TrainResult:
    """Load a run config YAML and train it (the ``mural train`` command); ``train_overrides``,
    ``data_overrides`` and ``head_overrides`` replace fields of its ``train``, ``data`` and
    ``model.head`` sections (validated like the file)."""
    run = load_run_config(config_path)
    changes = {"train": dict(train_overrides or {}), "data": dict(data_overrides or {})}
    if resolutions_override is not None:
        changes["train"]["resolutions"] = list(resolutions_override)
    if any(changes.values()) or head_overrides:
        data = run.model_dump(mode="json")
        for section, fields in changes.items():
            data[section].update(fields)
        data["model"]["head"].update(head_overrides or {})
        what = {**changes, "model.head": dict(head_overrides or {})}
        run = parse_config(data, RunConfig, f"{config_path} with {what}")
    return train(run, out_dir, resume=resume, progress=progress, shared_bn=shared_bn)


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated pillar sizes, got {text!r}") from None


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m mural.train.trainer",
        description="Train a detector from a run config (also under torchrun for DDP).",
    )
    p.add_argument("config", help="run config YAML (model, train, data)")
    p.add_argument("out_dir", help="output folder: checkpoints, log.jsonl, model.safetensors")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p.add_argument("--resolutions", type=_floats, default=None,
                   help="pillar sizes to train, e.g. 0.25,0.5 (default: the config's)")  # fmt: skip
    p.add_argument("--shared-bn", action="store_true",
                   help="one BatchNorm shared by all resolutions (the ablation)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    result = run_training(
        args.config, args.out_dir, args.resume, args.resolutions, args.shared_bn,
        not args.no_progress,
    )  # fmt: skip
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"trained {result.steps} steps in {result.seconds:.1f} s; weights: {result.checkpoint}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
