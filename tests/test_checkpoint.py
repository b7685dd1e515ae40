"""Checkpoints: safetensors + JSON round trip, clear errors, compatibility, no unpickling."""

from __future__ import annotations

import json
import pickle

import pytest
import torch
from _shared import TINY_MODEL as TINY  # noqa: F401

from mural.models.checkpoint import (
    SCHEMA_VERSION,
    CheckpointError,
    ResolutionMeta,
    build_from_checkpoint,
    check_compatible,
    checkpoint_paths,
    load_checkpoint,
    load_meta,
    load_state_strict,
    load_tree,
    save_checkpoint,
    save_tree,
    sha256_file,
)
from mural.models.config import ModelConfig
from mural.models.detector import Detector


def _config(**update) -> ModelConfig:
    return ModelConfig.model_validate(TINY | update)


def _model(seed: int = 0) -> Detector:
    torch.manual_seed(seed)
    return Detector(_config())


def test_round_trip_weights_and_metadata(tmp_path) -> None:
    model = _model()
    meta = save_checkpoint(tmp_path / "model", model, {"shared_bn": True}, step=12)
    weights, js = checkpoint_paths(tmp_path / "model")
    assert weights.name == "model.safetensors" and js.name == "model.json"
    data = json.loads(js.read_text())
    assert data["schema_version"] == SCHEMA_VERSION
    assert data["arch"] == "pointpillars" and data["class_names"] == ["car", "pedestrian"]
    assert data["step"] == 12 and data["extra"] == {"shared_bn": True}
    assert data["weights_sha256"] == sha256_file(weights) == meta.weights_sha256
    assert data["resolutions"] == [
        {"pillar_size": 0.25, "grid": [64, 64, 1], "synthesized": False},
        {"pillar_size": 0.5, "grid": [32, 32, 1], "synthesized": False},
    ]
    assert {"mural_version", "torch_version", "created"} <= set(data)
    for form in ("model", "model.safetensors", "model.json"):
        config, state, meta2 = load_checkpoint(tmp_path / form)
        assert config == model.config
        assert meta2.step == 12
        own = model.state_dict()
        assert state.keys() == own.keys()
        assert all(torch.equal(state[k], own[k]) for k in own)


def test_build_from_checkpoint_predicts_like_the_saved_model(tmp_path) -> None:
    model = _model().eval()
    save_checkpoint(tmp_path / "m.safetensors", model)
    rebuilt = build_from_checkpoint(tmp_path / "m")
    assert not rebuilt.training
    torch.manual_seed(1)
    pts = [torch.rand(300, 5) * torch.tensor([16, 16, 6, 1, 0]) - torch.tensor([8, 8, 3, 0, 0])]
    a, b = model(pts), rebuilt(pts)
    for ta, tb in zip(a.tasks, b.tasks, strict=True):
        assert torch.equal(ta.heatmap, tb.heatmap) and torch.equal(ta.regression, tb.regression)


def test_a_leaky_head_is_rebuilt_leaky(tmp_path) -> None:
    """The head's attribute leak is architecture: the checkpoint's config carries it, and a
    config without it (every model saved before it existed) keeps ReLU."""
    torch.manual_seed(0)
    leaky = Detector(_config(head=TINY["head"] | {"attribute_leak": 0.01}))
    save_checkpoint(tmp_path / "m", leaky)
    act = build_from_checkpoint(tmp_path / "m").head.attribute_heads[0]["vel"][2]
    assert isinstance(act, torch.nn.LeakyReLU) and act.negative_slope == 0.01
    assert isinstance(_model().head.attribute_heads[0]["vel"][2], torch.nn.ReLU)


def test_truncated_or_corrupted_weights_name_the_file(tmp_path) -> None:
    save_checkpoint(tmp_path / "model", _model())
    weights, js = checkpoint_paths(tmp_path / "model")
    good = weights.read_bytes()
    weights.write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match=r"model\.safetensors.*sha256"):
        load_checkpoint(weights)
    # with a matching hash the damage reaches safetensors, whose error is re-raised as ours
    meta = json.loads(js.read_text())
    meta["weights_sha256"] = sha256_file(weights)
    js.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"model\.safetensors: not a readable safetensors"):
        load_checkpoint(weights)
    weights.write_bytes(good[:4])
    meta["weights_sha256"] = sha256_file(weights)
    js.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="not a readable safetensors"):
        load_checkpoint(weights)


def test_missing_or_bad_json_and_missing_weights(tmp_path) -> None:
    save_checkpoint(tmp_path / "model", _model())
    weights, js = checkpoint_paths(tmp_path / "model")
    text = js.read_text()
    js.unlink()
    with pytest.raises(CheckpointError, match=r"model\.json: checkpoint metadata JSON not found"):
        load_checkpoint(weights)
    js.write_text("{not json")
    with pytest.raises(CheckpointError, match="model.json: not valid JSON"):
        load_checkpoint(weights)
    meta = json.loads(text)
    meta["schema_version"] = 99
    js.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="schema version 99"):
        load_meta(weights)
    js.write_text(text)
    weights.unlink()
    with pytest.raises(CheckpointError, match="weights file not found"):
        load_checkpoint(js)


def test_loading_never_unpickles(tmp_path, monkeypatch) -> None:
    save_checkpoint(tmp_path / "model", _model())
    optimizer = torch.optim.AdamW(_model().parameters())
    save_tree(tmp_path / "state", {"optimizer": optimizer.state_dict()})

    def refuse(*args, **kwargs):
        raise AssertionError("unpickling was attempted")

    monkeypatch.setattr(torch, "load", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    build_from_checkpoint(tmp_path / "model")
    load_tree(tmp_path / "state")


def test_state_dict_mismatch_names_keys(tmp_path) -> None:
    model = _model()
    state = model.state_dict()
    broken = dict(state)
    broken.pop("head.shared.0.weight")
    broken["extra.bias"] = torch.zeros(1)
    with pytest.raises(CheckpointError, match=r"missing keys \(first: head\.shared\.0\.weight\).*unexpected keys \(first: extra\.bias\)"):
        load_state_strict(model, broken, "x.safetensors")
    wide = Detector(_config(pfe={"channels": [16]}))
    with pytest.raises(CheckpointError, match=r"shape mismatches \(first: pfe\.linears\.0\.weight"):
        load_state_strict(wide, state, "x.safetensors")


def test_check_compatible_refuses_other_arch_classes_and_resolutions(tmp_path) -> None:
    meta = save_checkpoint(tmp_path / "model", _model())
    check_compatible(meta, _config())
    meta.arch = "pillarnet"
    with pytest.raises(CheckpointError, match="checkpoint X was trained for arch pillarnet, the config says pointpillars"):
        check_compatible(meta, _config(), "checkpoint X")
    meta.arch = "pointpillars"
    with pytest.raises(CheckpointError, match="classes"):
        check_compatible(meta, _config(class_names=["car", "pedestrian", "bus"]))
    with pytest.raises(CheckpointError, match=r"pillar sizes \[0.25, 0.5\], the config says \[0.5\]"):
        check_compatible(meta, _config(pillar_sizes=[0.5]))
    with pytest.raises(CheckpointError, match="point range"):
        check_compatible(meta, _config(point_range=[-16, -16, -3, 16, 16, 3]))
    # a synthesized slot is not a trained resolution
    meta.resolutions.append(ResolutionMeta(0.4, [40, 40, 1], synthesized=True))
    check_compatible(meta, _config())


def test_optimizer_state_tree_resumes_identically(tmp_path) -> None:
    def step(model, opt, seed):
        torch.manual_seed(seed)
        x = [torch.rand(200, 5) * 10 - 5]
        out = model(x)
        sum(t.heatmap.mean() + t.regression.mean() for t in out.tasks).backward()
        opt.step()
        opt.zero_grad()

    a = _model()
    opt_a = torch.optim.AdamW(a.parameters(), lr=1e-2, betas=(0.9, 0.99))
    step(a, opt_a, 0)
    tree = {"optimizer": opt_a.state_dict(), "rng": torch.get_rng_state(), "pair": (1, "x"), 3: [2.5]}
    save_tree(tmp_path / "state", tree)
    save_checkpoint(tmp_path / "model", a)
    back = load_tree(tmp_path / "state")
    assert back["pair"] == (1, "x") and back[3] == [2.5]
    assert torch.equal(back["rng"], tree["rng"])
    b = build_from_checkpoint(tmp_path / "model").train()
    opt_b = torch.optim.AdamW(b.parameters(), lr=1e-2, betas=(0.9, 0.99))
    opt_b.load_state_dict(back["optimizer"])
    assert opt_b.param_groups[0]["betas"] == (0.9, 0.99)
    step(a, opt_a, 1)
    step(b, opt_b, 1)
    for (name, pa), pb in zip(a.named_parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb), name


def test_save_tree_rejects_unknown_types(tmp_path) -> None:
    with pytest.raises(TypeError, match=r"tree\.bad"):
        save_tree(tmp_path / "s", {"bad": object()})
