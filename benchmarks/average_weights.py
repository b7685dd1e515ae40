"""Average the weights of checkpoints of one model: a uniform "model soup" (Wortsman et al. 2022).

Models fine-tuned from one start, on different data or in different runs, often average into
one that is as accurate as the best of them and more robust. Every floating-point tensor is
averaged, BatchNorm's running statistics included (an approximation: the average model's
activations are not the average of theirs, which is why the ingredients should share a
start); integer tensors (BatchNorm's batch counters) are taken from the first checkpoint. The
checkpoints must hold the same model: config, resolution slots and tensor names alike.

    python benchmarks/average_weights.py runs/A/model.safetensors runs/B/model.safetensors \\
        --out runs/soup/model.safetensors

The output's metadata names its ingredients and their weight hashes (``extra.averaged_from``).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import torch

from mural.models.checkpoint import (
    CheckpointError,
    CheckpointMeta,
    build_from_checkpoint,
    load_checkpoint,
    save_checkpoint,
)


def average_state(states: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The element-wise mean of ``states``' floating tensors; the first's others."""
    first = states[0]
    out = {}
    for name, tensor in first.items():
        if tensor.is_floating_point():
            out[name] = torch.stack([s[name].to(torch.float64) for s in states]).mean(0).to(
                tensor.dtype)
        else:
            out[name] = tensor.clone()
    return out


def _check_same_model(paths: Sequence[Path], metas: Sequence[CheckpointMeta]) -> None:
    for path, meta in zip(paths[1:], metas[1:], strict=True):
        if meta.model_config != metas[0].model_config:
            raise CheckpointError(f"{path}: another model config than {paths[0]}'s; only "
                                  "checkpoints of one model can be averaged")
        if meta.resolutions != metas[0].resolutions:
            raise CheckpointError(f"{path}: other resolution slots than {paths[0]}'s "
                                  f"({meta.pillar_sizes} against {metas[0].pillar_sizes})")


def average_checkpoints(paths: Sequence[str | Path], out: str | Path) -> Path:
    """Write the average of ``paths`` (two or more) to ``out``; returns the weights' path."""
    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise CheckpointError("averaging needs two or more checkpoints")
    loaded = [load_checkpoint(p) for p in paths]  # (config, tensors, meta), hashes checked
    states, metas = [state for _, state, _ in loaded], [meta for _, _, meta in loaded]
    _check_same_model(paths, metas)
    if any(s.keys() != states[0].keys() for s in states[1:]):
        raise CheckpointError("the checkpoints hold different tensors; they are not one model")
    model = build_from_checkpoint(paths[0])
    model.load_state_dict(average_state(states))
    ingredients = [{"path": str(p), "weights_sha256": m.weights_sha256}
                   for p, m in zip(paths, metas, strict=True)]
    save_checkpoint(out, model, {"averaged_from": ingredients}, step=metas[0].step,
                    resolutions=metas[0].resolutions)
    return Path(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", help="two or more .safetensors of one model")
    ap.add_argument("--out", required=True, help="the average's .safetensors (JSON beside it)")
    args = ap.parse_args(argv)
    try:
        path = average_checkpoints(args.checkpoints, args.out)
    except (CheckpointError, FileNotFoundError) as err:
        print(f"average_weights: error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {path}: the average of {len(args.checkpoints)} checkpoints")
    return 0


if __name__ == "__main__":
    sys.exit(main())
