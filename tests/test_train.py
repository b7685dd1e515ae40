"""Training: the one-cycle schedule, multi-resolution steps, logs and checkpoints, exact resume
after a kill, divergence handling, run configs, and two-process DDP."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import pytest
import safetensors.torch
import torch
import yaml
from _shared import TINY_MODEL, one_thread  # noqa: F401

import mural.train.trainer as trainer_module
from mural.config import ConfigError
from mural.data.dataset import cache_frames, random_frames
from mural.models.checkpoint import (
    CheckpointError,
    build_from_checkpoint,
    load_checkpoint,
    load_meta,
)
from mural.models.config import ModelConfig
from mural.models.detector import Detector
from mural.train.config import RunConfig, load_run_config
from mural.train.schedule import OneCycle
from mural.train.trainer import (
    DistInfo,
    TrainingDiverged,
    epoch_batches,
    run_training,
    steps_per_epoch,
    train,
)

REPO = Path(__file__).resolve().parents[1]



def _run(**train) -> RunConfig:
    return RunConfig.model_validate(
        {"model": TINY_MODEL, "train": {"epochs": 2, "batch_size": 2, "checkpoint_every": 2} | train}
    )


def _params(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _log(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


class Kill(Exception):
    """Stands in for the process being killed mid-step."""


def _kill_at(step: int, num_sizes: int):
    calls = {"n": 0}

    def hook(model, index, size):
        calls["n"] += 1
        if calls["n"] > (step - 1) * num_sizes:
            raise Kill

    return hook


# ----------------------------------------------------------------------------- schedule


def test_one_cycle_matches_openpcdet_shape() -> None:
    s = OneCycle(total_steps=100, lr_max=3e-3, div_factor=10, pct_start=0.4)
    assert s.lr_at(0) == pytest.approx(3e-4)
    assert s.lr_at(40) == pytest.approx(3e-3)  # peak at int(0.4 * 100)
    assert s.lr_at(20) == pytest.approx((3e-4 + 3e-3) / 2)  # cosine midpoint
    assert s.lr_at(100) == pytest.approx(3e-4 / 1e4)
    lrs = [s.lr_at(i) for i in range(101)]
    assert all(a < b for a, b in zip(lrs[:40], lrs[1:41], strict=True))
    assert all(a > b for a, b in zip(lrs[40:100], lrs[41:], strict=True))
    assert s.momentum_at(0) == pytest.approx(0.95)
    assert s.momentum_at(40) == pytest.approx(0.85)
    assert s.momentum_at(100) == pytest.approx(0.95)
    # momentum runs inversely to the learning rate
    moms = [s.momentum_at(i) for i in range(101)]
    assert all((a - b) * (c - d) <= 0 for a, b, c, d in zip(lrs, lrs[1:], moms, moms[1:], strict=False))


def test_one_cycle_is_close_to_torch_one_cycle_lr() -> None:
    total, lr = 250, 2e-3
    ours = OneCycle(total, lr)
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([p], lr=lr)
    ref = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=total, pct_start=0.4, div_factor=10)
    worst_lr = worst_mom = 0.0
    for i in range(total):
        worst_lr = max(worst_lr, abs(opt.param_groups[0]["lr"] - ours.lr_at(i)) / lr)
        worst_mom = max(worst_mom, abs(opt.param_groups[0]["betas"][0] - ours.momentum_at(i)))
        opt.step()
        ref.step()
    # the same curve, one iteration apart at the phase boundaries
    assert worst_lr < 3 / total and worst_mom < 0.3 / total


def test_one_cycle_sets_lr_and_beta1() -> None:
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([p], betas=(0.9, 0.99))
    lr, mom = OneCycle(10, 1e-2).apply(opt, 4)
    assert opt.param_groups[0]["lr"] == lr == pytest.approx(1e-2)
    assert opt.param_groups[0]["betas"] == (mom, 0.99)
    with pytest.raises(ValueError, match="pct_start"):
        OneCycle(10, 1e-2, pct_start=1.5)


# ----------------------------------------------------------------------------- data order


def test_epoch_batches_shard_the_data_between_ranks() -> None:
    from mural.data.dataset import FrameDataset

    ds = FrameDataset(random_frames(7, background_points=10), ["car"])
    ranks = [DistInfo(r, 2, r, torch.device("cpu"), False) for r in range(2)]
    b0, b1 = (epoch_batches(ds, 2, 0, 0, r) for r in ranks)
    flat0, flat1 = sum(b0, []), sum(b1, [])
    assert len(b0) == len(b1) == steps_per_epoch(7, 2, 2) == 2
    assert set(flat0) | set(flat1) == set(range(7))
    assert len(set(flat0) & set(flat1)) <= 1  # one index repeats to pad 7 to 8
    assert epoch_batches(ds, 2, 1, 0, ranks[0]) != b0  # reshuffled each epoch


# ----------------------------------------------------------------------------- training


def test_multi_resolution_training_writes_log_and_checkpoints(tmp_path) -> None:
    calls = []
    frames = random_frames(6, seed=1)
    result = train(_run(), tmp_path, frames_train=frames, progress=False,
                   on_resolution=lambda m, i, s: calls.append((i, s)))  # fmt: skip
    assert result.steps == result.total_steps == 6
    # one forward per resolution per step, in order
    assert calls == [(0, 0.25), (1, 0.5)] * 6
    log = _log(tmp_path)
    assert [r["step"] for r in log] == list(range(1, 7))
    sched = OneCycle(6, 3e-3)
    for r in log:
        assert r["lr"] == pytest.approx(sched.lr_at(r["step"] - 1))
        assert set(r["losses"]) == {"0.250", "0.500"}
        assert r["loss"] == pytest.approx(sum(v["total"] for v in r["losses"].values()), rel=1e-5)
        assert r["seconds"] > 0 and math.isfinite(r["grad_norm"])
    assert [r["epoch"] for r in log] == [0, 0, 0, 1, 1, 1]
    # ONE optimizer step per batch, however many resolutions
    tensors = safetensors.torch.load_file(str(tmp_path / "checkpoints/step_00000006/state.safetensors"))
    steps = {float(t) for t in tensors.values() if t.ndim == 0}
    assert steps == {6.0}
    # keep_checkpoints=2 keeps the last two; latest points at the final one
    kept = sorted(p.name for p in (tmp_path / "checkpoints").glob("step_*"))
    assert kept == ["step_00000004", "step_00000006"]
    assert (tmp_path / "checkpoints/latest").read_text().strip() == "step_00000006"
    meta = load_meta(result.checkpoint)
    assert meta.step == 6 and meta.pillar_sizes == [0.25, 0.5]
    model = build_from_checkpoint(result.checkpoint)
    own = result.model.state_dict()
    assert all(torch.equal(v, own[k].cpu()) for k, v in model.state_dict().items())


def test_single_resolution_run_trains_one_size(tmp_path) -> None:
    result = train(_run(resolutions=[0.5], epochs=1), tmp_path, frames_train=random_frames(4),
                   progress=False)  # fmt: skip
    assert all(set(r["losses"]) == {"0.500"} for r in _log(tmp_path))
    meta = load_meta(result.checkpoint)
    assert meta.pillar_sizes == [0.5]
    assert meta.extra["run_config"]["model"]["pillar_sizes"] == [0.5]


def test_loss_goes_down_on_a_fixed_batch(tmp_path) -> None:
    frames = random_frames(2, seed=3)
    run = _run(epochs=12, batch_size=2, augment=None, lr=5e-3, resolutions=[0.5], checkpoint_every=100)
    train(run, tmp_path, frames_train=frames, progress=False)
    losses = [r["loss"] for r in _log(tmp_path)]
    assert sum(losses[-3:]) < 0.7 * sum(losses[:3])


def test_killed_run_resumes_to_identical_weights(tmp_path) -> None:
    frames = random_frames(6, seed=2)
    straight = train(_run(), tmp_path / "a", frames_train=frames, progress=False)
    # killed inside step 5 (checkpoints at 2 and 4): resume restarts mid-epoch at step 5
    with pytest.raises(Kill):
        train(_run(), tmp_path / "b", frames_train=frames, progress=False, on_resolution=_kill_at(5, 2))
    assert (tmp_path / "b/checkpoints/latest").read_text().strip() == "step_00000004"
    assert not (tmp_path / "b/model.safetensors").exists()
    resumed = train(_run(), tmp_path / "b", resume=True, frames_train=frames, progress=False)
    assert resumed.resumed_from == 4 and resumed.steps == 6
    a, b = _params(straight.model), _params(resumed.model)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])][:3]
    log_a, log_b = _log(tmp_path / "a"), _log(tmp_path / "b")
    assert [r["step"] for r in log_b] == list(range(1, 7))
    assert [r["loss"] for r in log_a] == [r["loss"] for r in log_b]


def _no_data(*args: object) -> None:
    raise AssertionError("the data was made before the run folder was checked")


def test_resume_needs_a_checkpoint_and_fresh_runs_need_an_empty_folder(tmp_path, monkeypatch) -> None:
    frames = random_frames(2)
    with pytest.raises(CheckpointError, match="nothing to resume"):
        train(_run(epochs=1), tmp_path, resume=True, frames_train=frames, progress=False)
    # said before the data is made (simulating a config's scenes takes minutes)
    monkeypatch.setattr(trainer_module, "frames_from_config", _no_data)
    with pytest.raises(CheckpointError, match="nothing to resume"):
        train(_run(epochs=1), tmp_path, resume=True, progress=False)
    train(_run(epochs=1), tmp_path, frames_train=frames, progress=False)
    with pytest.raises(CheckpointError, match="already holds a training run"):
        train(_run(epochs=1), tmp_path, frames_train=frames, progress=False)
    with pytest.raises(CheckpointError, match="steps in all"):
        train(_run(epochs=3), tmp_path, resume=True, frames_train=frames, progress=False)
    with pytest.raises(CheckpointError, match=r"pillar sizes \[0.25, 0.5\], the config says \[0.5\]"):
        train(_run(epochs=1, resolutions=[0.5]), tmp_path, resume=True, frames_train=frames,
              progress=False)  # fmt: skip


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path) -> None:
    frames = random_frames(6)
    calls = {"n": 0}

    def poison(model, index, size):
        calls["n"] += 1
        if calls["n"] == 5:  # step 3, first resolution
            with torch.no_grad():
                model.head.shared[0].weight.fill_(float("nan"))

    with pytest.raises(TrainingDiverged, match="diverged at step 3") as info:
        train(_run(), tmp_path, frames_train=frames, progress=False, on_resolution=poison)
    assert info.value.step == 3
    assert "step_00000002" in str(info.value)
    assert (tmp_path / "checkpoints/latest").read_text().strip() == "step_00000002"
    good = build_from_checkpoint(tmp_path / "checkpoints/step_00000002/model")
    assert all(torch.isfinite(v).all() for v in good.state_dict().values())
    assert not (tmp_path / "model.safetensors").exists()
    assert [r["step"] for r in _log(tmp_path)] == [1, 2]


# ----------------------------------------------------------------------------- configs


def _on_first_forward(check: Callable[[str, torch.nn.Module], None]) -> tuple[Callable, list[str]]:
    """An ``on_resolution`` hook that calls ``check(name, norm)`` for every resolution-aware
    BatchNorm at the run's first forward pass, and the names it checked."""
    from mural.models.norm import ResolutionAwareBatchNorm

    checked: list[str] = []

    def hook(model: torch.nn.Module, index: int, size: float) -> None:
        if checked:
            return
        for name, m in model.named_modules():
            if isinstance(m, ResolutionAwareBatchNorm):
                check(name, m)
                checked.append(name)

    return hook, checked


def test_init_from_a_single_resolution_run_fills_every_batchnorm_slot(tmp_path) -> None:
    single = train(_run(resolutions=[0.25], epochs=1), tmp_path / "single",
                   frames_train=random_frames(2), progress=False)  # fmt: skip
    start = safetensors.torch.load_file(str(single.checkpoint.with_suffix(".safetensors")))

    def same_as_single(name: str, norm: torch.nn.Module) -> None:
        # every slot starts from the single-resolution run's statistics
        assert all(torch.equal(s.running_mean, start[f"{name}.running_mean"]) for s in norm.slots)

    hook, checked = _on_first_forward(same_as_single)
    multi = train(_run(init_from=str(single.checkpoint), epochs=1), tmp_path / "multi",
                  frames_train=random_frames(2), progress=False, on_resolution=hook)
    assert checked and load_meta(multi.checkpoint).resolution_aware_bn


def test_init_from_a_multires_checkpoint_keeps_each_slot_and_drops_synthesized(tmp_path) -> None:
    from mural.anytime.synthesis import synthesize

    sizes = [0.2, 0.25, 0.5]  # grids 80, 64, 32: three, so that synthesis can fit
    multi = train(_run(resolutions=sizes, epochs=1), tmp_path / "multi",
                  frames_train=random_frames(2), progress=False)  # fmt: skip
    synth = tmp_path / "synth"
    synthesize(multi.checkpoint, [48], synth)
    start = safetensors.torch.load_file(str(multi.checkpoint.with_suffix(".safetensors")))

    def own_slot_each(name: str, norm: torch.nn.Module) -> None:
        assert norm.num_slots == len(sizes)  # the synthesized slot is not trained on
        assert all(torch.equal(s.running_var, start[f"{name}.slots.{k}.running_var"])
                   for k, s in enumerate(norm.slots))  # fmt: skip

    hook, checked = _on_first_forward(own_slot_each)
    again = train(_run(resolutions=sizes, init_from=str(synth), epochs=1), tmp_path / "again",
                  frames_train=random_frames(2), progress=False, on_resolution=hook)
    assert checked and [r.pillar_size for r in load_meta(again.checkpoint).resolutions] == sizes
    cases = (({"resolutions": [0.25, 0.5]}, "trained at"), ({"resolutions": [0.25]}, "resolution-aware"))
    for n, (other, why) in enumerate(cases):
        with pytest.raises(CheckpointError, match=why):
            train(_run(init_from=str(synth), epochs=1, **other), tmp_path / f"bad{n}",
                  frames_train=random_frames(2), progress=False)  # fmt: skip


def test_init_from_a_multires_checkpoint_can_train_a_synthesized_slot(tmp_path) -> None:
    """A run that trains a size the checkpoint only synthesized starts that slot from the
    synthesized BatchNorm, and keeps the trained ones as they were."""
    from mural.anytime.synthesis import synthesize

    sizes = [0.2, 0.25, 0.5]
    multi = train(_run(resolutions=sizes, epochs=1), tmp_path / "multi",
                  frames_train=random_frames(2), progress=False)  # fmt: skip
    synth = tmp_path / "synth"
    synthesize(multi.checkpoint, [40], synth)  # 0.4 m: range / grid, to float precision
    start = safetensors.torch.load_file(str(synth.with_suffix(".safetensors")))
    run_sizes = [0.2, 0.25, 0.4, 0.5]

    def from_checkpoint(name: str, norm: torch.nn.Module) -> None:
        assert norm.num_slots == 4
        for k, want in enumerate((0, 1, 3, 2)):  # slot 3 of the checkpoint is the synthesized
            assert torch.equal(norm.slots[k].running_var, start[f"{name}.slots.{want}.running_var"])

    hook, checked = _on_first_forward(from_checkpoint)
    again = train(_run(resolutions=run_sizes, init_from=str(synth), epochs=1), tmp_path / "again",
                  frames_train=random_frames(2), progress=False, on_resolution=hook)
    assert checked and not any(r.synthesized for r in load_meta(again.checkpoint).resolutions)
    with pytest.raises(CheckpointError, match="synthesized at"):
        train(_run(resolutions=[0.2, 0.25, 0.5, 1.0], init_from=str(synth), epochs=1),
              tmp_path / "bad", frames_train=random_frames(2), progress=False)  # fmt: skip


def test_run_config_rejects_unknown_keys_and_wrong_types(tmp_path) -> None:
    good = {"model": TINY_MODEL, "train": {"epochs": 1}}
    cases = [
        ({"train": {"epochs": 1, "epoch": 2}}, "train.epoch"),
        ({"train": {"epochs": "many"}}, "train.epochs"),
        ({"train": {"augment": {"flip": True}}}, "train.augment.flip"),
        ({"data": {"seeds": [5, 1]}}, "data.seeds"),
        ({"train": {"resolutions": [0.3]}}, "0.3"),
        ({"extra": 1}, "extra"),
    ]
    for change, field in cases:
        path = tmp_path / "run.yaml"
        path.write_text(yaml.safe_dump(good | change))
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            load_run_config(path)


def _shipped_configs() -> list[Path]:
    return sorted((REPO / "configs").glob("*.yaml"))


@pytest.mark.parametrize("path", _shipped_configs(), ids=lambda p: p.name)
def test_shipped_config_builds_and_trains_one_step(path: Path) -> None:
    run = load_run_config(path)
    try:
        model = Detector(run.model)
    except ImportError as err:  # e.g. the sparse backbone of pillarnet/centerpoint
        pytest.skip(f"{path.name}: arch {run.model.arch} is not buildable here ({err})")
    # the full-size weights on a cropped range: the coarsest pillar size on a grid of about 64
    # cells keeps one step cheap (the dense convolutions' cost follows the grid area)
    size = max(run.resolutions)
    stride = run.model.total_stride
    half = stride * math.ceil(64 / stride) * size / 2
    r = run.model.point_range
    crop = run.model.model_copy(update={"point_range": (-half, -half, r[2], half, half, r[5])})
    model.set_grid(crop.grid_for(size))
    torch.manual_seed(0)
    lo, hi = torch.tensor(crop.point_range[:3]), torch.tensor(crop.point_range[3:])
    xyz = lo + torch.rand(3000, 3) * (hi - lo)
    pts = torch.cat([xyz, torch.rand(3000, 1), torch.zeros(3000, 1)], 1)
    box = torch.tensor([[1.0, 2.0, -1.0, 4.0, 2.0, 1.6, 0.3, 1.0, 0.0]])
    out = model([pts])
    loss = model.loss(out, [box], [[run.model.class_names[0]]]).total
    loss.backward()
    assert math.isfinite(float(loss.detach()))
    assert all(p.grad is not None for p in model.parameters())


def _cached_run_yaml(tmp_path: Path) -> Path:
    """A one-step run config whose frame cache (two random frames) is already written."""
    from mural.data.sim.recipe import load_recipe

    cache = tmp_path / "cache"
    key = {"recipe": load_recipe("train").model_dump(mode="json"), "seeds": [0, 1],
           "keyframes_per_scene": 2}  # fmt: skip
    cache_frames(random_frames(2), cache, key)
    config = {
        "model": TINY_MODEL,
        "train": {"epochs": 1, "batch_size": 2},
        "data": {"recipe": "train", "seeds": [0, 1], "keyframes_per_scene": 2, "cache_dir": str(cache)},
    }
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def test_run_training_reads_the_frame_cache_and_overrides_resolutions(tmp_path) -> None:
    path = _cached_run_yaml(tmp_path)
    result = run_training(path, tmp_path / "out", resolutions_override=[0.5], shared_bn=True,
                          progress=False)  # fmt: skip
    meta = load_meta(result.checkpoint)
    assert meta.pillar_sizes == [0.5] and meta.extra["shared_bn"] is True
    assert result.steps == 1
    with pytest.raises(ConfigError, match="0.3"):
        run_training(path, tmp_path / "out2", resolutions_override=[0.3], progress=False)


def test_run_training_head_overrides_set_the_loss_weights_kept_with_the_model(tmp_path) -> None:
    path = _cached_run_yaml(tmp_path)
    weights = [1.0] * 8 + [1.0, 1.0]
    result = run_training(path, tmp_path / "out", head_overrides={"code_weights": weights},
                          progress=False)  # fmt: skip
    config, _, _ = load_checkpoint(result.checkpoint)
    assert config.head.code_weights == weights
    with pytest.raises(ConfigError, match="code_weights"):
        run_training(path, tmp_path / "out2", head_overrides={"code_weights": [1.0] * 8},
                     progress=False)  # fmt: skip


def test_training_on_simulated_frames(tmp_path) -> None:
    config = {
        "model": TINY_MODEL | {"point_range": [-32, -32, -3, 32, 32, 3], "pillar_sizes": [0.5, 1.0]},
        "train": {"epochs": 1, "batch_size": 1},
        "data": {"recipe": "train", "seeds": [0, 1], "keyframes_per_scene": 2},
    }
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(config))
    result = run_training(path, tmp_path / "out", progress=False)
    assert result.steps == 2
    assert (tmp_path / "out/frame_cache/index.json").is_file()


# ----------------------------------------------------------------------------- DDP

DDP_SCRIPT = """
import os, sys, torch, safetensors.torch
torch.set_num_threads(1)
from mural.data.dataset import random_frames
from mural.train.config import RunConfig
from mural.train.trainer import train
out = sys.argv[1]
run = RunConfig.model_validate({{"model": {model}, "train": {{"epochs": 1, "batch_size": 2}}}})
result = train(run, out, frames_train=random_frames(8, seed=4), progress=False)
rank = int(os.environ["RANK"])
params = {{k: v.detach().contiguous() for k, v in result.model.named_parameters()}}
safetensors.torch.save_file(params, os.path.join(out, f"rank{{rank}}.safetensors"))
"""


def test_two_process_ddp_keeps_ranks_identical(tmp_path) -> None:
    script = tmp_path / "ddp.py"
    script.write_text(textwrap.dedent(DDP_SCRIPT.format(model=repr(TINY_MODEL))))
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(script), str(tmp_path / "out")]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r0 = safetensors.torch.load_file(str(tmp_path / "out/rank0.safetensors"))
    r1 = safetensors.torch.load_file(str(tmp_path / "out/rank1.safetensors"))
    assert r0.keys() == r1.keys()
    assert all(torch.equal(r0[k], r1[k]) for k in r0)
    # they trained: the weights moved away from the seeded initialisation
    torch.manual_seed(0)
    init = dict(Detector(ModelConfig.model_validate(TINY_MODEL)).named_parameters())
    assert any(not torch.equal(init[k], r0[k]) for k in r0)
    # 8 frames over 2 ranks in batches of 2: 2 steps, logged once (rank 0 only)
    assert [r["step"] for r in _log(tmp_path / "out")] == [1, 2]
    assert load_meta(tmp_path / "out/model").extra["world_size"] == 2


def test_training_log_counts_a_resumed_step_once_and_tolerates_a_torn_last_line(
    tmp_path: Path,
) -> None:
    """A resumed run logs the steps after its last checkpoint again: the last record counts."""
    import json

    from mural.train.log import TrainingLogError, read_training_log

    recs = [{"step": s, "seconds": t, "time": 100.0 + i}
            for i, (s, t) in enumerate([(1, 1.0), (2, 9.0), (2, 2.0), (3, 3.0)])]
    log = tmp_path / "log.jsonl"
    log.write_text("".join(json.dumps(r) + "\n" for r in recs) + '{"step": 4, "sec')
    got = read_training_log(log)
    assert got.steps == 3 and got.step_seconds == (1.0, 2.0, 3.0)
    assert got.train_seconds == 6.0 and got.median_step_seconds == 2.0
    assert got.elapsed_seconds == 3.0
    log.write_text('{"step": 1, "sec\n' + json.dumps(recs[0]) + "\n")
    with pytest.raises(TrainingLogError, match="line 1"):
        read_training_log(log)
    with pytest.raises(TrainingLogError, match="not found"):
        read_training_log(tmp_path / "absent.jsonl")


def test_extra_caches_add_their_frames_after_the_base_data(tmp_path, monkeypatch) -> None:
    from mural.train import trainer

    extra = random_frames(3, seed=7)
    cache_frames(extra, tmp_path / "drives")
    base = random_frames(2)
    monkeypatch.setattr(trainer, "_base_frames", lambda run, out, info: base)
    run = RunConfig.model_validate({"model": TINY_MODEL,
                                    "data": {"extra_caches": [str(tmp_path / "drives")]}})
    frames = trainer.frames_from_config(run, tmp_path, DistInfo(0, 1, 0, torch.device("cpu"), False))
    assert [f.token for f in (frames[i] for i in range(len(frames)))] == \
        [f.token for f in [*base, *extra]]


def test_train_only_trains_the_named_part_and_keeps_the_rest_as_it_was(tmp_path) -> None:
    start = train(_run(resolutions=[0.5], epochs=1), tmp_path / "start",
                  frames_train=random_frames(4), progress=False)  # fmt: skip
    before = safetensors.torch.load_file(str(start.checkpoint))
    tuned = train(_run(resolutions=[0.5], epochs=1, init_from=str(start.checkpoint),
                       train_only=["head.attribute_heads"]), tmp_path / "tuned",
                  frames_train=random_frames(4, seed=5), progress=False)  # fmt: skip
    after = _params(tuned.model)
    changed = {k for k in before if not torch.equal(before[k], after[k].cpu())}
    assert changed and all(k.startswith("head.attribute_heads.") for k in changed)
    # BatchNorm statistics inside the trained part move; those outside (frozen) do not
    assert any(k.endswith("running_mean") for k in changed)
    assert any(k.startswith("bev.") and k.endswith("running_mean") for k in before)


def test_train_only_must_name_modules_of_the_model(tmp_path) -> None:
    with pytest.raises(ValueError, match=r"\['heads'\], not modules of the model; its top-level "
                                         r"modules: pfe, bev, head"):
        train(_run(resolutions=[0.5], train_only=["heads"]), tmp_path, frames_train=random_frames(2),
              progress=False)
    with pytest.raises(ValueError, match="train_only must name one or more"):
        _run(train_only=[])
