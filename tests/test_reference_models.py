"""The committed reference models in ``reference/``: what the manifest promises holds, and
each model detects at every resolution it carries."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from _shared import one_thread, random_points  # noqa: F401 - one_thread: autouse fixture

from mural.anytime.timing import apply_resolution
from mural.models.checkpoint import build_from_checkpoint, sha256_file
from mural.types import Detections

REFERENCE = Path(__file__).resolve().parents[1] / "reference"
MANIFEST = json.loads((REFERENCE / "MANIFEST.json").read_text())
MODELS = MANIFEST["models"]


def test_the_demo_model_is_shipped() -> None:
    assert "mural_pp_synth" in {m["name"] for m in MODELS}


@pytest.mark.parametrize("entry", MODELS, ids=[m["name"] for m in MODELS])
def test_file_matches_the_manifest(entry: dict) -> None:
    path = REFERENCE / entry["file"]
    assert path.stat().st_size == entry["size_bytes"] <= MANIFEST["max_bytes"]
    assert sha256_file(path) == entry["sha256"]


@pytest.mark.parametrize("entry", MODELS, ids=[m["name"] for m in MODELS])
def test_model_detects_at_every_resolution_it_carries(entry: dict) -> None:
    model = build_from_checkpoint(REFERENCE / entry["file"]).eval()
    carried = [(round(r.pillar_size, 3), "synthesized" if r.synthesized else "trained")
               for r in model.resolutions]
    assert carried == [(round(r["pillar_size"], 3), r["kind"]) for r in entry["resolutions"]]
    pts = random_points(4000, 5, seed=1)
    pts[:, :3] = pts[:, :3] * np.array([20.0, 20.0, 1.5], np.float32)
    pts[:, 4] = 0.0
    for r in model.resolutions:
        apply_resolution(model, r)
        det = model.predict([torch.from_numpy(pts)])[0]
        assert isinstance(det, Detections)
        assert np.isfinite(det.boxes).all() and np.isfinite(det.scores).all()
