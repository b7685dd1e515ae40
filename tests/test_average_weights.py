"""benchmarks/average_weights.py: the element-wise mean of one model's checkpoints."""

from __future__ import annotations

import pytest
import torch
from _benchmarks import load_benchmark
from _shared import TINY_MODEL

from mural.models.checkpoint import CheckpointError, load_checkpoint, load_meta, save_checkpoint
from mural.models.config import ModelConfig
from mural.models.detector import Detector

avg = load_benchmark("average_weights")


def _saved(tmp_path, name: str, seed: int, **update) -> str:  # noqa: ANN001
    torch.manual_seed(seed)
    model = Detector(ModelConfig.model_validate(TINY_MODEL | update))
    for m in model.modules():  # give BatchNorm statistics that differ between the two
        if isinstance(m, torch.nn.BatchNorm2d | torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)
            m.num_batches_tracked.fill_(seed + 1)
    save_checkpoint(tmp_path / name, model, step=10 * seed)
    return str(tmp_path / f"{name}.safetensors")


def test_average_is_the_mean_of_floats_and_the_firsts_integers(tmp_path) -> None:  # noqa: ANN001
    a, b = _saved(tmp_path, "a", 1), _saved(tmp_path, "b", 2)
    out = avg.average_checkpoints([a, b], tmp_path / "soup.safetensors")
    sa, sb, so = (load_checkpoint(p)[1] for p in (a, b, out))
    floats = [k for k, t in sa.items() if t.is_floating_point()]
    assert any("running_var" in k for k in floats) and any(not torch.equal(sa[k], sb[k])
                                                           for k in floats)
    for k in floats:
        torch.testing.assert_close(so[k], (sa[k] + sb[k]) / 2)
    counters = [k for k in sa if k.endswith("num_batches_tracked")]
    assert counters and all(torch.equal(so[k], sa[k]) for k in counters)
    meta = load_meta(out)
    assert meta.step == 10 and [i["path"] for i in meta.extra["averaged_from"]] == [a, b]


def test_checkpoints_of_another_model_are_refused(tmp_path) -> None:  # noqa: ANN001
    a = _saved(tmp_path, "a", 1)
    other = _saved(tmp_path, "o", 2, pillar_sizes=[0.5])
    with pytest.raises(CheckpointError, match="another model config"):
        avg.average_checkpoints([a, other], tmp_path / "soup")
    with pytest.raises(CheckpointError, match="two or more"):
        avg.average_checkpoints([a], tmp_path / "soup")
    assert avg.main([a, str(tmp_path / "missing.safetensors"), "--out", str(tmp_path / "s")]) == 2
